"""The regimes where pretraining may pay: ``label_scarce`` (pretraining on a separate pool, the task
stage on 200-20,000 windows) and ``transfer`` (pretraining on five SUMO networks, the task on the
sixth): the ``pretrain_data`` key, the ``windows`` and ``network`` axes, quick runs end to end on the
synthetic root, and the errors that say what is missing."""

import json
from pathlib import Path

import pytest
import torch
import yaml

from rmp.cli import main
from rmp.experiments import runner
from rmp.experiments.report import build_rows, figure_x_value, line_series, render_markdown
from rmp.experiments.spec import load_study, make_run

from .checks import assert_quick_result

WINDOWS = (50, 200, 1000, 5000, 20000)


def test_label_scarce_expands_one_pretraining_per_seed_and_mask():
    study = load_study("label_scarce")
    # the grid, the mask ablation beside its pointwise row, three fine-tuning recipes beside the default one and the
    # transferred decoder at 50 and 200 windows (seeds 1 and 2 too at 50), the plateau schedule at 200 and 20,000, the two masks at 50 and 200 and
    # the annealed pretraining at 50, 200 and 1,000, the weight average at 50 and 200
    assert len(study.runs) == 5 * 3 * 3 + 2 * 3 + 3 + 2 + 2 + 4 + 4 + 3 + 4
    transferred = {(run.windows, run.seed) for run in study.runs if run.pretrained and run.init_decoder}
    assert transferred == {(50, 0), (50, 1), (50, 2), (200, 0)}
    by_name = {run.name: run for run in study.runs}
    for seed in study.seeds:
        for windows in WINDOWS:
            for init in ("scratch", "scratch_plateau", "rmp-decoder_fresh"):
                run = by_name[f"autobot_ego-motion-{init}-w{windows}-seed{seed}"]
                assert run.windows == windows and run.fraction is None and run.fields()["windows"] == windows
    for run in study.runs:
        assert study.data_root(run) == Path("data/sumo")
        if run.pretrained:
            assert study.pretrain_root(run) == Path("data/sumo-pool")
    keys = {run.pretrain_key for run in study.runs if run.pretrained}
    # every windows value shares its seed's pretraining; the two ablation masks add one each, the annealed one (seed 0) one
    assert len(keys) == 3 * len(study.seeds) + 1
    default = {run.pretrain_key for run in study.runs
               if run.pretrained and run.profile == "pointwise" and run.seed == 0 and run.pretrain_schedule == "cosine"}
    assert default == {"autobot_ego-pointwise-r75-all-seed0"}
    ablation = {run.name for run in study.runs if run.pretrained and run.profile != "pointwise"}
    assert "autobot_ego-motion-rmp-suffix50-decoder_fresh-w1000-seed0" in ablation
    assert {(run.windows, run.seed) for run in study.runs if run.profile in ("suffix", "long_patch")} == {
        (1000, 0), (1000, 1), (1000, 2), (50, 0), (200, 0)}
    assert study.budget.plateau is not None and study.report.figure_x == "windows"


def test_the_fine_tuning_recipe_axes_name_the_run_and_reach_only_the_fine_tuning(tmp_path):
    """``encoder_lr`` / ``encoder_warmup`` set ``finetune.encoder_lr_scale`` / ``encoder_warmup_steps`` of the
    fine-tuning stage; the pretraining is shared, and a default run's config is the one saved before."""
    study = load_study("label_scarce")
    recipes = {(r.encoder_lr, r.encoder_warmup): r for r in study.runs if r.pretrained and r.windows == 200 and r.seed == 0
               and not r.init_decoder and r.schedule == "cosine" and r.profile == "pointwise" and r.pretrain_schedule == "cosine"
               and r.ema is None}
    assert set(recipes) == {(1.0, 0), (0.1, 0), (1.0, 300), (0.1, 300)}
    assert recipes[0.1, 300].name == "autobot_ego-motion-rmp-decoder_fresh-elr0.1-ewarm300-w200-seed0"
    assert recipes[1.0, 0].name == "autobot_ego-motion-rmp-decoder_fresh-w200-seed0"
    assert len({r.pretrain_key for r in recipes.values()}) == 1
    transferred = [r for r in study.runs if r.pretrained and r.init_decoder]
    assert sorted((r.windows, r.seed) for r in transferred) == [(50, 0), (50, 1), (50, 2), (200, 0)]
    assert {r.pretrain_key for r in transferred if r.seed == 0} == {recipes[1.0, 0].pretrain_key}
    assert "encoder at 0.1 x the learning rate, encoder held for 300 steps" in group_label_of(recipes[0.1, 300])

    def tune(run, stage="finetune"):
        cfg = runner.stage_config(study, run, stage, Path("data/sumo"), tmp_path / run.name / stage, pretrained="x.ckpt",
                                  train_windows=20000)
        return cfg.finetune.encoder_lr_scale, cfg.finetune.encoder_warmup_steps

    assert tune(recipes[0.1, 300]) == (0.1, 300)
    assert tune(recipes[1.0, 300]) == (1.0, 300)
    assert tune(recipes[1.0, 0]) == (1.0, 0)
    assert tune(recipes[0.1, 300], "pretrain") == (1.0, 0)  # the recipe is the fine-tuning's, not the pretraining's
    scratch = make_run({"model": "autobot_ego", "init": "scratch", "task": "motion", "seed": 0, "profile": None, "ratio": None,
                        "target_policy": None, "init_decoder": None, "freeze_encoder": None, "encoder_lr": 0.1})
    assert scratch.encoder_lr is None and "elr" not in scratch.name
    for bad, match in ((0, "encoder_lr must be a number > 0"), (True, "encoder_lr must be"), ("slow", "encoder_lr must be")):
        with pytest.raises(ValueError, match=match):
            make_run({**recipes[1.0, 0].fields(), "encoder_lr": bad})
    with pytest.raises(ValueError, match="encoder_warmup must be a whole number"):
        make_run({**recipes[1.0, 0].fields(), "encoder_warmup": 2.5})


def test_the_plateau_schedule_axis_names_the_run_and_reaches_only_the_task_stage(tmp_path):
    study = load_study("label_scarce")
    annealed = {(r.init, r.windows): r for r in study.runs if r.schedule == "plateau"}
    assert set(annealed) == {(init, w) for init in ("scratch_plateau", "rmp") for w in (200, 20000)}
    rmp = annealed["rmp", 200]
    assert rmp.name == "autobot_ego-motion-rmp-decoder_fresh-w200-lrplateau-seed0"
    assert "learning rate halved on plateaus" in group_label_of(rmp)
    default = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-decoder_fresh-w200-seed0")
    assert rmp.pretrain_key == default.pretrain_key  # the pretraining is shared: the schedule is the task stage's

    def schedule(run, stage):
        return runner.stage_config(study, run, stage, Path("data/sumo"), tmp_path / run.name / stage, pretrained="x.ckpt",
                                   amount=100 if run.init == "scratch" else None, train_windows=20000).optim.schedule

    assert schedule(rmp, "finetune") == "plateau" and schedule(rmp, "pretrain") == "cosine"
    assert schedule(annealed["scratch_plateau", 20000], "scratch") == "plateau"
    assert schedule(default, "finetune") == "cosine"
    # a default run's config has no optim.schedule override: the stages saved before the axis still match
    assert not any("optim.schedule" in item for item in study.overrides)
    with pytest.raises(ValueError, match="schedule must be one of"):
        make_run({**default.fields(), "schedule": "step"})


def test_the_pretraining_schedule_axis_has_its_own_pretraining_and_reaches_only_that_stage(tmp_path):
    study = load_study("label_scarce")
    annealed = {r.windows: r for r in study.runs if r.pretrain_schedule == "plateau"}
    assert set(annealed) == {50, 200, 1000}
    run = annealed[200]
    default = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-decoder_fresh-w200-seed0")
    assert run.name == "autobot_ego-motion-rmp-decoder_fresh-prelrplateau-w200-seed0"
    assert "pretraining's learning rate halved on plateaus" in group_label_of(run)
    # a pretraining of its own, shared by the three window counts; the default pretraining keeps its folder
    assert run.pretrain_key == "autobot_ego-pointwise-r75-all-lrplateau-seed0"
    assert default.pretrain_key == "autobot_ego-pointwise-r75-all-seed0"
    assert {r.pretrain_key for r in annealed.values()} == {run.pretrain_key}

    def schedule(item, stage):
        return runner.stage_config(study, item, stage, Path("data/sumo"), tmp_path / item.name / stage, pretrained="x.ckpt",
                                   train_windows=20000).optim.schedule

    assert schedule(run, "pretrain") == "plateau" and schedule(run, "finetune") == "cosine"
    assert schedule(default, "pretrain") == "cosine"
    # scratch has no pretraining: the axis is None there, and results written before the axis read as cosine
    assert all(r.pretrain_schedule is None for r in study.runs if r.init != "rmp")
    assert all(r.pretrain_schedule == "cosine" for r in study.runs if r.pretrained and r not in annealed.values())
    old = {key: value for key, value in default.fields().items() if key != "pretrain_schedule"}
    assert make_run(old) == default
    with pytest.raises(ValueError, match="pretrain_schedule must be one of"):
        make_run({**default.fields(), "pretrain_schedule": "step"})


def group_label_of(run) -> str:
    from rmp.experiments.spec import group_label

    return group_label(run.fields())


def test_transfer_puts_the_network_into_both_roots_and_the_pretraining_key():
    study = load_study("transfer")
    assert len(study.runs) == 2 * 2 * 3 * 3
    run = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-decoder_fresh-w500-net_rilsa-seed1")
    assert run.network == "rilsa" and run.windows == 500
    assert study.data_root(run) == Path("data/sumo-transfer/rilsa")
    assert study.pretrain_root(run) == Path("data/sumo-transfer/without-rilsa")
    keys = {(r.network, r.seed): r.pretrain_key for r in study.runs if r.pretrained}
    # one pretraining per network and seed, shared by both windows values; distinct pretraining data, distinct keys
    assert len(set(keys.values())) == len(keys) == 2 * 3
    assert keys[("grid", 0)] == "autobot_ego-pointwise-r75-all-net_grid-seed0"
    assert {r.pretrain_key for r in study.runs if r.pretrained and r.network == "grid" and r.seed == 0} == {keys[("grid", 0)]}
    # the Δ tables pair a row with the reference of its own windows and network
    references = dict(study.report.references)
    assert set(references) == {"vs scratch (equal total budget)", "vs scratch (own plateau)"}


def test_the_window_sets_are_nested_and_the_same_for_every_init(synthetic_root, tmp_path):
    """``data.limit_train`` takes the first N windows: the 200 lie inside the 1,000, and every init of a
    seed trains on the same ones."""
    from rmp.data.loader import ScenarioDataModule

    study = load_study("label_scarce")
    for windows in WINDOWS:
        runs = [r for r in study.runs if r.windows == windows and r.seed == 1 and r.profile in (None, "pointwise")
                and not r.init_decoder]  # the transferred decoder at 50 windows: the same windows, another recipe
        assert sorted(r.init for r in runs) == ["rmp", "scratch", "scratch_plateau"]
        limits = {runner.limit_for(r, 20000, 32) for r in runs}
        assert limits == ({None} if windows == 20000 else {windows})  # all 20,000: the config of the whole split
        configs = [runner.stage_config(study, r, "finetune" if r.pretrained else "scratch", Path("data/sumo"), tmp_path / r.name,
                                       pretrained="x.ckpt", amount=None if r.pretrained else 100, train_windows=20000)
                   for r in runs]
        assert len({(c.data.root, c.data.limit_train, c.seed) for c in configs}) == 1
    full = ScenarioDataModule(synthetic_root, batch_size=16, workers=0).dataset("train")
    small, large = (ScenarioDataModule(synthetic_root, batch_size=16, workers=0, limit_train=n)._subset(full, n) for n in (16, 48))
    assert len(small) == 16 and len(large) == 48
    for index in range(16):  # the first windows of the split, the same in both sets
        assert torch.equal(small[index]["agent_states"], large[index]["agent_states"])
        assert torch.equal(small[index]["agent_states"], full[index]["agent_states"])


def _quick(study: str, data: Path, out: Path, *only: str) -> dict[str, dict]:
    committed = sorted(Path("results", study).glob("*.json"))
    assert main(["experiment", study, "--quick", "--data", str(data), "--out", str(out), "--only", *only]) == 0
    results = {path.stem: json.loads(path.read_text()) for path in (out / "results" / study).glob("*.json")}
    assert (out / "report" / f"{study}.md").exists() and (out / "report" / f"{study}.png").exists()
    assert sorted(Path("results", study).glob("*.json")) == committed  # quick runs never write into results/
    for result in results.values():
        assert_quick_result(result)
    return results


def test_quick_label_scarce_pretrains_on_its_own_root(synthetic_root, tmp_path):
    rmp_name, scratch_name = "autobot_ego-motion-rmp-decoder_fresh-w48-seed0", "autobot_ego-motion-scratch-w48-seed0"
    results = _quick("label_scarce", synthetic_root, tmp_path, rmp_name, scratch_name)
    assert sorted(results) == [rmp_name, scratch_name]
    pool = tmp_path / "runs" / "pretrain-data"  # the quick pretraining root: a copy, so each stage's root shows
    assert sorted(p.name for p in pool.iterdir()) == ["train", "val"]
    rmp, scratch = results[rmp_name], results[scratch_name]
    assert Path(rmp["config"]["pretrain"]["data"]["root"]) == pool and Path(rmp["data"]["pretrain_root"]) == pool
    assert rmp["config"]["pretrain"]["data"]["limit_train"] is None  # the pretraining sees the whole pool
    for result, stage in ((rmp, "finetune"), (scratch, "scratch")):
        assert Path(result["config"][stage]["data"]["root"]) == synthetic_root
        assert result["config"][stage]["data"]["limit_train"] == 48
        assert result["fields"]["windows"] == result["data"]["task_train_windows"] == 48 and result["fields"]["fraction"] is None
    assert scratch["data"]["pretrain_root"] is None
    # scratch under the plateau budget: the scenarios its RMP pair saw
    assert scratch["compute"]["total_samples"] == rmp["compute"]["total_samples"]
    report = (tmp_path / "report" / "label_scarce.md").read_text()
    change = report.split("## Relative change vs scratch (equal total budget)")[1].split("##")[0]
    assert "48 training windows" in change and "pretraining on the train and val splits of" in report


def test_quick_transfer_records_the_network(synthetic_root, tmp_path):
    names = ["autobot_ego-motion-rmp-decoder_fresh-w48-net_grid-seed0", "autobot_ego-motion-scratch_plateau-w48-net_rilsa-seed0"]
    results = _quick("transfer", synthetic_root, tmp_path, *names)
    assert sorted(results) == sorted(names)
    rmp, own = results[names[0]], results[names[1]]
    assert rmp["fields"]["network"] == "grid" and own["fields"]["network"] == "rilsa"
    assert Path(rmp["data"]["pretrain_root"]) == tmp_path / "runs" / "pretrain-data-grid"
    assert (tmp_path / "runs" / "transfer" / "pretrain" / "autobot_ego-pointwise-r75-all-net_grid-seed0").is_dir()
    assert "network grid" in (tmp_path / "report" / "transfer.md").read_text()


def test_missing_roots_and_too_many_windows_are_refused_with_the_way_out(synthetic_root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the studies' relative roots (data/...) are not there
    transfer = load_study("transfer")
    layout = runner.Layout.for_study(transfer, tmp_path / "out")
    with pytest.raises(ValueError, match=r"data/sumo-transfer/grid/train: no cache there for the task data .*"
                                         r"`rmp data sumo data/sumo-transfer/grid --networks grid --train-windows 3000"):
        runner.prepare_data(transfer, transfer.runs, None, layout)
    scarce = load_study("label_scarce")
    layout = runner.Layout.for_study(scarce, tmp_path / "out")
    with pytest.raises(ValueError, match=r"data/sumo-pool/train: no cache there for the pretraining data .*`rmp data sumo "
                                         r"data/sumo-pool --train-windows 100000 --val-windows 3000 --test-windows 100 --seed 7`"):
        runner.prepare_data(scarce, scarce.runs, synthetic_root, layout)
    assert "--networks spider,rand,braunschweig,a10,rilsa" in runner.data_command(Path("data/sumo-transfer/without-grid"))
    with pytest.raises(ValueError, match=r"windows=200, but .*train holds 96 training windows"):
        runner.prepare_data(scarce, scarce.runs, synthetic_root, layout, pretrain_data=synthetic_root)
    small = make_run({"model": "autobot_ego", "init": "scratch", "task": "motion", "seed": 0, "windows": 8})
    with pytest.raises(ValueError, match="less than one training batch"):
        runner.limit_for(small, 96, 16)
    with pytest.raises(ValueError, match="holds 96 windows"):
        runner.limit_for(make_run({**small.fields(), "windows": 97}), 96, 16)


@pytest.mark.parametrize(("change", "match"), [
    ({"runs": [{"init": "scratch", "windows": 100, "fraction": 0.5}]}, "sets both fraction and windows"),
    ({"runs": [{"init": "scratch", "windows": 0}]}, "windows must be a whole number"),
    ({"runs": [{"init": "scratch", "network": "grid"}]}, "neither data nor pretrain_data names"),
    ({"data": "data/{network}", "runs": [{"init": "scratch"}]}, "sets no network"),
    ({"data": "data/{net}", "runs": [{"init": "scratch", "network": "grid"}]}, r"only \{network\} and \{benchmark\} are put in"),
    ({"data": "data/{network}", "runs": [{"init": "scratch", "network": "a/b"}]}, "network must be a name"),
    ({"runs": [{"init": "scratch", "benchmark": "sumo_v2"}]}, r"sets benchmark=sumo_v2, but neither data .* \{benchmark\}"),
    ({"data": "data/{benchmark}", "runs": [{"init": "scratch"}]}, "sets no benchmark"),
    ({"data": "data/{benchmark}", "runs": [{"init": "scratch", "benchmark": "../x"}]}, "benchmark must be a name"),
])
def test_bad_windows_and_network_specs_are_refused(tmp_path, change, match):
    spec = {"budget": {"pretrain": 2, "finetune": 2, "validate_every": 2}, "defaults": {"model": "autobot_ego"},
            "runs": [{"init": "scratch"}], **change}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ValueError, match=match):
        load_study(path)


def _result(init: str, seed: int, value: float, **fields) -> dict:
    run = make_run({"model": "autobot_ego", "init": init, "task": "motion", "seed": seed, "profile": "pointwise", "ratio": 0.75,
                    "target_policy": "all", "init_decoder": False, "freeze_encoder": False, **fields})
    stages = {"pretrain": 10, "finetune": 10} if init == "rmp" else {"scratch": 20}
    windows = run.windows if run.windows is not None else int(20000 * run.fraction)
    result_fields = {**run.fields(), "windows": windows}
    if "windows" not in fields:  # written before the windows axis and fields.windows existed
        result_fields = {k: v for k, v in result_fields.items() if k not in ("windows", "network")}
    return {"study": "label_scarce", "run": run.name, "group": run.group, "fields": result_fields, "seed": seed, "quick": False,
            "data": {"root": "data/sumo", "train_windows": 20000, "task_train_windows": windows},
            "evaluation": {"split": "test", "task": "motion", "scored": "model", "agents": "focal", "scenarios": 3000},
            "metrics": {"nuscenes": {"min_ade": value}, "argoverse": {"min_ade": value}},
            "constant_velocity": {"agents": "focal", "nuscenes": {"min_ade": 2.0}},
            "compute": {"unit": "steps", "total_samples": 640, "matched_to": None,
                        "stages": {s: {"steps": n, "batch_size": 32, "seconds": 1.0, "budget": n} for s, n in stages.items()}},
            "config": {"finetune" if init == "rmp" else "scratch": {"model": {"num_modes": 6}}}, "curve": {"points": []}}


def test_the_windows_figure_reads_old_results_and_the_tables_pair_equal_windows():
    study = load_study("label_scarce")
    results = [_result(init, seed, value + 0.01 * seed, windows=windows)
               for init, base in (("rmp", 1.0), ("scratch", 1.5), ("scratch_plateau", 1.2))
               for windows, value in ((200, base + 0.4), (1000, base)) for seed in (0, 1)]
    old = _result("scratch", 0, 1.1)  # fraction 1.0, no fields.windows: placed at its task_train_windows
    rows = build_rows(results + [old], study)
    assert figure_x_value(next(r for r in rows if r.results[0] is old), "windows") == 20000.0
    series = line_series(rows, "windows")
    scratch = series["AutoBot-Ego, motion, scratch (equal total budget)"]
    assert sorted(figure_x_value(r, "windows") for r in scratch) == [200.0, 1000.0, 20000.0]
    text = render_markdown(study, results, "label_scarce.png")
    table = text.split("## Relative change vs scratch (own plateau)")[1].split("##")[0]
    # RMP at 200 windows (1.4, 1.41) against scratch_plateau at 200 (1.6, 1.61): -12.5 %, not against the 1,000
    line = next(line for line in table.splitlines() if line.startswith("| AutoBot-Ego, motion, RMP") and "200 training" in line)
    assert "scratch (own plateau) (200 training windows)" in line and "-12.5 % (better)" in line


def test_the_weight_average_axis_names_the_run_and_reaches_only_the_task_stage(tmp_path):
    study = load_study("label_scarce")
    averaged = {(r.init, r.windows): r for r in study.runs if r.ema is not None}
    assert set(averaged) == {(init, w) for init in ("scratch_plateau", "rmp") for w in (50, 200)}
    rmp = averaged["rmp", 200]
    default = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-decoder_fresh-w200-seed0")
    assert rmp.name == "autobot_ego-motion-rmp-decoder_fresh-w200-ema0.995-seed0"
    assert "weights averaged (EMA 0.995)" in group_label_of(rmp)
    assert rmp.pretrain_key == default.pretrain_key  # the pretraining is shared

    def decay(run, stage):
        return runner.stage_config(study, run, stage, Path("data/sumo"), tmp_path / run.name / stage, pretrained="x.ckpt",
                                   train_windows=20000).optim.ema_decay

    assert decay(rmp, "finetune") == 0.995 and decay(rmp, "pretrain") is None
    assert decay(averaged["scratch_plateau", 50], "scratch") == 0.995 and decay(default, "finetune") is None
    old = {key: value for key, value in default.fields().items() if key != "ema"}  # a result written before the axis
    assert make_run(old) == default
    for bad in (1.0, 0, True, "0.9"):
        with pytest.raises(ValueError, match="ema must be a decay"):
            make_run({**default.fields(), "ema": bad})


def test_a_kept_pretraining_is_reused_without_its_pool(synthetic_root, tmp_path, monkeypatch):
    """A fresh clone holds the committed pretraining stages but not the 100,000-window pool: the runs
    that fine-tune from a kept pretraining need no pool, their JSON records the pool's size from an
    earlier result; a pretraining still to train does need it."""
    monkeypatch.chdir(tmp_path)  # data/sumo-pool is not there
    scarce = load_study("label_scarce")
    layout = runner.Layout.for_study(scarce, tmp_path / "out")
    fine = [run for run in scarce.runs if run.name == "autobot_ego-motion-rmp-w50-seed1"]
    other = [run for run in scarce.runs if run.name == "autobot_ego-motion-rmp-decoder_fresh-w50-seed0"]
    kept = layout.results / "stages" / "pretrain" / fine[0].pretrain_key
    kept.mkdir(parents=True)
    (kept / "train_summary.json").write_text(json.dumps({"steps": 1500, "stopped": "plateau"}))
    with pytest.raises(ValueError, match=r"data/sumo-pool/train: no cache there for the pretraining and no result .* records its "
                                         r"window count \(make it with `rmp data sumo data/sumo-pool"):
        runner.prepare_data(scarce, fine, synthetic_root, layout)
    runner.write_json(layout.results / "earlier.json", {"data": {"pretrain_root": "data/sumo-pool", "pretrain_train_windows": 100000}})
    roots = runner.prepare_data(scarce, fine, synthetic_root, layout)
    assert roots[fine[0].name].pretrain == Path("data/sumo-pool") and roots[fine[0].name].task == synthetic_root
    assert runner._pretrain_windows(Path("data/sumo-pool"), layout) == 100000
    with pytest.raises(ValueError, match=r"data/sumo-pool/train: no cache there for the pretraining data"):
        runner.prepare_data(scarce, fine + other, synthetic_root, layout)  # seed 0's pretraining is not kept here
