"""Study specs: every shipped study expands, names are unique, budgets are matched."""

from pathlib import Path

import pytest

from rmp.experiments.runner import scratch_amount, stage_config, validation_schedule
from rmp.experiments.spec import list_studies, load_study

STUDIES = ("motion", "conditional", "occlusion", "data_efficiency", "ablations", "curves")


def test_the_six_studies_ship():
    assert set(STUDIES) <= set(list_studies())


@pytest.mark.parametrize("name", STUDIES)
def test_every_study_expands_at_full_and_quick_size(name):
    study = load_study(name)
    names = [run.name for run in study.runs]
    assert len(names) == len(set(names))
    assert len(study.seeds) >= 3 and {run.seed for run in study.runs} == set(study.seeds)
    assert any(run.init == "scratch" for run in study.runs) and any(run.init == "rmp" for run in study.runs)
    assert study.estimate, "state the expected wall time in the YAML"
    # every group has every seed
    groups: dict[str, set[int]] = {}
    for run in study.runs:
        groups.setdefault(run.group, set()).add(run.seed)
    assert all(seeds == set(study.seeds) for seeds in groups.values())
    quick = load_study(name, quick=True)
    assert quick.quick and len(quick.runs) < len(study.runs)
    assert quick.budget.scratch_total < study.budget.scratch_total


def test_runs_that_need_the_same_pretraining_share_it():
    study = load_study("data_efficiency")
    keys = {run.pretrain_key for run in study.runs if run.init == "rmp"}
    assert len(keys) == len(study.seeds)  # four data shares, one pretraining per seed
    ablations = load_study("ablations")
    keys = {run.pretrain_key for run in ablations.runs if run.init == "rmp"}
    # 9 mask recipes + the hidden-cell loss; frozen encoder and fresh decoder reuse the default's
    assert len(keys) == 10 * len(ablations.seeds)
    assert all(run.pretrain_key is None for run in ablations.runs if run.init == "scratch")


def test_scratch_budget_is_pretraining_plus_finetuning(tmp_path):
    study = load_study("motion")
    rmp = next(r for r in study.runs if r.init == "rmp")
    scratch = next(r for r in study.runs if r.init == "scratch" and r.model == rmp.model)
    short = next(r for r in study.runs if r.init == "scratch_ft" and r.model == rmp.model)
    windows = {"train_windows": 20000}
    pre = stage_config(study, rmp, "pretrain", tmp_path, tmp_path / "p", **windows)
    tune = stage_config(study, rmp, "finetune", tmp_path, tmp_path / "f", pretrained="x.ckpt", **windows)
    batches = {"pretrain": pre.data.batch_size, "finetune": tune.data.batch_size, "scratch": tune.data.batch_size}
    base = stage_config(study, scratch, "scratch", tmp_path, tmp_path / "s", amount=scratch_amount(study, scratch, batches), **windows)
    ft_only = stage_config(study, short, "scratch", tmp_path, tmp_path / "t", amount=scratch_amount(study, short, batches), **windows)
    assert base.trainer.max_steps * base.data.batch_size == (
        pre.trainer.max_steps * pre.data.batch_size + tune.trainer.max_steps * tune.data.batch_size)
    assert ft_only.trainer.max_steps == tune.trainer.max_steps
    assert (pre.mask.profile, pre.mask.ratio, pre.stage, tune.finetune.pretrained) == ("pointwise", 0.75, "pretrain", "x.ckpt")
    assert base.trainer.max_time is None and base.seed == scratch.seed


def test_bad_specs_are_refused_with_the_reason(tmp_path):
    def write(text: str) -> Path:
        path = tmp_path / "study.yaml"
        path.write_text(text)
        return path

    good = "budget: {pretrain: 100, finetune: 100, validate_every: 50}\nruns:\n  - {model: autobot_ego, init: [scratch, rmp]}\n"
    assert len(load_study(write(good)).runs) == 2
    with pytest.raises(ValueError, match="not a multiple of validate_every"):
        load_study(write(good.replace("finetune: 100", "finetune: 120")))
    with pytest.raises(ValueError, match="unknown axes"):
        load_study(write(good.replace("init: [", "inits: [")))
    with pytest.raises(ValueError, match="init must be one of"):
        load_study(write(good.replace("rmp]", "pretrained]")))
    with pytest.raises(ValueError, match="matches no run"):
        load_study(write(good)).select(["hivt*"])


@pytest.mark.parametrize("every, epoch, length, per_epochs", [(100, 625, 600, None), (100, 31, 25, 4), (2, 6, 6, None),
                                                             (2, 1, 1, 2), (125, 625, 625, None), (50, 7, 5, 10)])
def test_validation_lands_on_global_multiples_of_the_interval(every, epoch, length, per_epochs):
    """Lightning counts val_check_interval inside an epoch: epochs are cut so that validations (and
    last.ckpt) fall on every global multiple of the interval, the final step of a budget included."""
    got, overrides = validation_schedule(every, epoch)
    assert got == length and (length % every == 0 or every % length == 0)
    if per_epochs is None:
        assert f"trainer.val_check_interval={every}" in overrides
    else:
        assert f"trainer.check_val_every_n_epoch={per_epochs}" in overrides and per_epochs * length == every
    assert (f"trainer.limit_train_batches={length}" in overrides) == (length < epoch)
    steps = [epoch_index * length + batch + 1 for epoch_index in range(300) for batch in range(length)]
    validated = [s for s in steps if (per_epochs is None and (s - 1) % length % every == every - 1)
                 or (per_epochs is not None and s % (length * per_epochs) == 0)]
    assert validated[:5] == [every * k for k in range(1, 6)]
