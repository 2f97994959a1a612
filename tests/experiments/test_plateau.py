"""Studies that train each stage to a plateau (``budget.plateau``: Lightning's EarlyStopping) and the
``scratch_plateau`` baseline, end to end on the synthetic root with a tiny AutoBot-Ego: the stop
reasons and best steps recorded, the best checkpoint evaluated, reruns skipped."""

import json
from pathlib import Path

import pytest
import yaml

from rmp.cli import main
from rmp.experiments import runner
from rmp.experiments.spec import DEFAULT_CAP_FACTOR, DEFAULT_PATIENCE, INIT_LABELS, Plateau, load_study, make_run
from rmp.training.checkpoints import read_checkpoint

from .checks import assert_quick_result

TINY = ["data.workers=0", "data.max_agents=6", "data.max_polylines=16", "data.batch_size=16", "data.eval_batch_size=32",
        "trainer.limit_val_batches=1", "trainer.log_every_n_steps=1", "optim.warmup_steps=2", "trainer.logger=none"]
MODELS = {"autobot_ego": {"overrides": ["model.hidden_dim=32", "model.num_heads=4", "model.feedforward_dim=64"]}}


def _study(path: Path, name: str, budget: dict, runs: list, overrides: list[str] = (), **extra) -> Path:
    spec = {"study": name, "title": name, "seeds": [0], "budget": budget, "models": MODELS, "overrides": TINY + list(overrides),
            "defaults": {"model": "autobot_ego"}, "runs": runs, "evaluate": {"split": "test", "scored": "model"}, **extra}
    file = path / f"{name}.yaml"
    file.write_text(yaml.safe_dump(spec))
    return file


def _run(file: Path, data: Path, out: Path) -> dict[str, dict]:
    assert main(["experiment", str(file), "--quick", "--data", str(data), "--out", str(out)]) == 0
    return {path.stem: json.loads(path.read_text()) for path in (out / "results" / file.stem).glob("*.json")}


@pytest.fixture(scope="module")
def frozen(synthetic_root, tmp_path_factory):
    """A study whose validation cannot improve (learning rate 0): every stage, the pretraining
    included, stops one validation after its first (patience 1), at step 4 of the cap of 8."""
    folder = tmp_path_factory.mktemp("plateau")
    file = _study(folder, "frozen", {"plateau": {"patience": 1, "max_steps": 8}, "validate_every": 2},
                  [{"init": ["rmp", "scratch_plateau"]}], ["optim.lr=0.0"],
                  report={"references": [{"label": "vs scratch (own plateau)", "set": {"init": "scratch_plateau"}}]})
    return file, folder / "out", _run(file, synthetic_root, folder / "out")


def test_a_stage_that_cannot_improve_stops_on_its_plateau(frozen):
    _, out, results = frozen
    assert sorted(results) == ["autobot_ego-motion-rmp-seed0", "autobot_ego-motion-scratch_plateau-seed0"]
    rmp = results["autobot_ego-motion-rmp-seed0"]
    for stage, monitor in (("pretrain", "val/hidden_min_ade"), ("finetune", "val/min_ade")):
        compute = rmp["compute"]["stages"][stage]
        assert compute["stopped"] == "plateau" and compute["monitor"] == monitor
        # the first validation is the best; the next one does not improve and the patience (1) runs out
        assert compute["steps"] == compute["last_step"] == 4 and compute["best_step"] == 2
        assert compute["patience"] == 1 and compute["cap"] == compute["budget"] == 8 and compute["min_delta"] == 0.0
        assert compute["best_value"] > 0
    assert rmp["compute"]["plateau"] == {"patience": 1, "max_steps": 8, "min_delta": 0.0}
    # the fine-tuning started from the pretraining's best state, the evaluation read the fine-tuning's
    assert rmp["config"]["finetune"]["finetune"]["pretrained"].endswith("best.ckpt")
    assert rmp["evaluation"]["checkpoint"] == "best"
    summary = json.loads((out / "runs" / "frozen" / "autobot_ego-motion-rmp-seed0" / "finetune" / "train_summary.json").read_text())
    assert summary["stopped"] == "plateau" and summary["best_step"] == 2 and summary["steps"] == 4
    assert read_checkpoint(summary["best"])["global_step"] == 2 and read_checkpoint(summary["last"])["global_step"] == 4
    for result in results.values():
        assert_quick_result(result)
        assert result["fields"]["windows"] == result["data"]["task_train_windows"] == 96


def test_scratch_plateau_is_labelled_and_read_on_its_best_checkpoint(frozen):
    _, out, results = frozen
    own = results["autobot_ego-motion-scratch_plateau-seed0"]
    assert own["label"] == INIT_LABELS["scratch_plateau"] == "scratch (own plateau)"
    compute = own["compute"]["stages"]["scratch"]
    assert compute["stopped"] == "plateau" and compute["steps"] == 4 and compute["best_step"] == 2
    assert own["compute"]["matched_to"] == "own plateau" and own["evaluation"]["checkpoint"] == "best"
    assert own["config"]["scratch"]["trainer"]["early_stopping"] == {"monitor": "val/min_ade", "patience": 1, "min_delta": 0.0}
    report = (out / "report" / "frozen.md").read_text()
    assert "AutoBot-Ego, motion, scratch (own plateau)" in report and "vs scratch (own plateau)" in report
    assert "best validated state" in report and "stopped on it" in report
    # the validation a recipe is chosen on: the stage's best value and step
    assert f"best validation {compute['best_value']:.3f} at step 2)" in report


def test_a_rerun_skips_the_finished_runs(frozen, synthetic_root, monkeypatch, capsys):
    file, out, results = frozen
    before = {path.name: path.stat().st_mtime_ns for path in (out / "results" / "frozen").glob("*.json")}

    def refuse(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(runner, "execute", refuse)
    assert main(["experiment", str(file), "--quick", "--data", str(synthetic_root), "--out", str(out)]) == 0
    assert f"ran 0, skipped {len(results)}" in capsys.readouterr().out
    assert {path.name: path.stat().st_mtime_ns for path in (out / "results" / "frozen").glob("*.json")} == before


def test_the_cap_stops_a_stage_that_still_improves(synthetic_root, tmp_path):
    file = _study(tmp_path, "capped", {"plateau": {"patience": 3, "max_steps": 2}, "validate_every": 2}, [{"init": "scratch_plateau"}])
    result = _run(file, synthetic_root, tmp_path / "out")["autobot_ego-motion-scratch_plateau-seed0"]
    compute = result["compute"]["stages"]["scratch"]
    assert compute["stopped"] == "cap" and compute["steps"] == compute["cap"] == 2 and compute["best_step"] == 2
    assert result["evaluation"]["checkpoint"] == "best"


def test_scratch_plateau_of_a_steps_budget_gets_the_default_patience(tmp_path):
    file = _study(tmp_path, "fixed", {"unit": "steps", "pretrain": 3, "finetune": 3, "validate_every": 3},
                  [{"init": ["rmp", "scratch", "scratch_plateau"]}])
    study = load_study(file)
    run = next(r for r in study.runs if r.init == "scratch_plateau")
    # the equal total budget is (3 + 3) x 16 scenarios = 2 scratch steps of 48; the cap 4 x that, rounded
    # up to a validation
    plateau = runner.plateau_for(study, run, {"pretrain": 16, "finetune": 16, "scratch": 48})
    assert plateau == Plateau(patience=DEFAULT_PATIENCE, max_steps=9) and DEFAULT_CAP_FACTOR == 4
    assert run.pretrain_key is None and run.profile is None and run.group == "autobot_ego-motion-scratch_plateau"
    with pytest.raises(ValueError, match="init must be one of"):
        make_run({**run.fields(), "init": "scratch_forever"})


def test_scratch_under_a_plateau_budget_gets_the_steps_its_rmp_run_took(tmp_path):
    file = _study(tmp_path, "matched", {"plateau": {"patience": 2, "max_steps": 8}, "validate_every": 2},
                  [{"init": ["rmp", "scratch", "scratch_ft"]}])
    study = load_study(file)
    rmp, scratch, tuned = study.runs
    layout = runner.Layout.for_study(study, tmp_path / "out")
    assert [study.needs_pair(r) for r in study.runs] == [False, True, True]
    batches = {"pretrain": 16, "finetune": 16, "scratch": 32}
    with pytest.raises(ValueError, match="which has no result yet; run it first"):
        runner._measured_steps(study, scratch, layout, batches)
    runner.write_json(layout.results / f"{rmp.name}.json",
                      {"compute": {"stages": {"pretrain": {"samples": 6 * 16}, "finetune": {"samples": 4 * 16}}}})
    assert runner._measured_steps(study, scratch, layout, batches) == (5, "pretraining + fine-tuning")
    assert runner._measured_steps(study, tuned, layout, batches) == (2, "fine-tuning only")


@pytest.mark.parametrize(("budget", "match"), [
    ({"plateau": {"patience": 2, "max_steps": 8}, "pretrain": 4, "validate_every": 2}, "budget.pretrain is not used"),
    ({"plateau": {"patience": 2, "max_steps": 7}, "validate_every": 2}, "not a multiple of validate_every"),
    ({"plateau": {"patience": 0, "max_steps": 8}, "validate_every": 2}, "patience >= 1"),
    ({"plateau": {"patience": 2}, "validate_every": 2}, "needs 'max_steps'"),
    ({"plateau": {"patience": 2, "max_steps": 8, "delta": 1}, "validate_every": 2}, "unknown keys in 'budget.plateau'"),
    ({"unit": "minutes", "pretrain": 1, "finetune": 1, "validate_every": 2}, "scratch_plateau needs a steps budget"),
])
def test_bad_plateau_budgets_are_refused(tmp_path, budget, match):
    with pytest.raises(ValueError, match=match):
        load_study(_study(tmp_path, "bad", budget, [{"init": "scratch_plateau"}]))


def test_early_stopping_config_is_checked():
    from rmp.training.config import load_config

    config = load_config(["sumo/autobot_ego/scratch.yaml"], ["trainer.early_stopping.patience=3"])
    assert config.trainer.early_stopping.patience == 3 and load_config(["sumo/autobot_ego/scratch.yaml"]).trainer.early_stopping is None
    for override, match in (("trainer.early_stopping.patience=0", "patience must be"),
                            ("trainer.early_stopping.wait=3", "unknown keys in 'trainer.early_stopping'"),
                            ("trainer.early_stopping=5", "must be null or a group")):
        with pytest.raises(ValueError, match=match):
            load_config(["sumo/autobot_ego/scratch.yaml"], [override])


def test_a_run_saved_before_early_stopping_existed_still_resumes():
    from rmp.training.commands import config_changes

    old = {"trainer": {"max_steps": 4}}  # a config.yaml written before the key was added
    assert config_changes(old, {"trainer": {"max_steps": 4, "early_stopping": None}}) == []
    assert config_changes(old, {"trainer": {"max_steps": 4, "early_stopping": {"patience": 2}}}) == ["trainer.early_stopping.patience"]
