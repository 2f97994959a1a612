"""``rmp experiment NAME --quick`` end to end on the synthetic root: results, seeds, compute, reruns."""

import json
import shutil
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from rmp.cli import main
from rmp.experiments import runner
from rmp.experiments.runner import Layout, write_json
from rmp.experiments.spec import load_study, make_run
from rmp.training.checkpoints import read_checkpoint, write_checkpoint

from .checks import assert_quick_result

# two seeds of AutoBot-Ego, RMP (transferred and fresh decoder), scratch and scratch for RMP's wall-clock:
# 2 pretrainings (shared by both RMP rows), 4 fine-tunings, 4 scratch runs
ONLY = ["--only", "autobot_ego-motion-rmp-*", "autobot_ego-motion-scratch-*", "autobot_ego-motion-scratch_time-*"]
RUNS = sorted(f"autobot_ego-motion-{init}-seed{seed}" for init in ("rmp", "rmp-decoder_fresh", "scratch", "scratch_time") for seed in (0, 1))


@pytest.fixture(scope="module")
def quick_motion(synthetic_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    assert main(["experiment", "motion", "--quick", "--data", str(synthetic_root), "--out", str(out), *ONLY]) == 0
    results = {path.stem: json.loads(path.read_text()) for path in (out / "results" / "motion").glob("*.json")}
    return out, results


def test_quick_study_runs_end_to_end(quick_motion):
    out, results = quick_motion
    assert sorted(results) == RUNS
    for result in results.values():
        assert_quick_result(result)
    report = (out / "report" / "motion.md").read_text()
    assert "Quick mode" in report and "AutoBot-Ego, motion, RMP + fine-tune" in report
    assert (out / "report" / "motion.png").exists()
    # shared pretraining checkpoints: one per seed, under the study's run folder
    assert sorted(p.name for p in (out / "runs" / "motion" / "pretrain").iterdir()) == [
        "autobot_ego-pointwise-r75-all-seed0", "autobot_ego-pointwise-r75-all-seed1"]
    assert not list((out / "results" / "motion").glob(".*tmp"))


def test_results_of_different_seeds_differ(quick_motion):
    _, results = quick_motion
    for init in ("rmp", "scratch"):
        a, b = (results[f"autobot_ego-motion-{init}-seed{seed}"]["metrics"]["argoverse"] for seed in (0, 1))
        assert a["min_ade"] != b["min_ade"] and a["min_fde"] != b["min_fde"]


def test_scratch_gets_the_pretraining_plus_finetuning_budget(quick_motion):
    _, results = quick_motion
    study = load_study("motion", quick=True)
    for seed in (0, 1):
        rmp = results[f"autobot_ego-motion-rmp-seed{seed}"]["compute"]
        scratch = results[f"autobot_ego-motion-scratch-seed{seed}"]["compute"]
        assert rmp["stages"]["pretrain"]["steps"] == study.budget.pretrain
        assert rmp["stages"]["finetune"]["steps"] == study.budget.finetune
        assert scratch["stages"]["scratch"]["steps"] == rmp["stages"]["pretrain"]["steps"] + rmp["stages"]["finetune"]["steps"]
        assert scratch["total_samples"] == rmp["total_samples"] and scratch["matched_to"] == "pretraining + fine-tuning"
        # fine-tuning starts from, and the evaluation reads, the state of the final step
        for stage in (*rmp["stages"].values(), *scratch["stages"].values()):
            assert stage["last_step"] == stage["steps"] == stage["budget"]
        # equal wall-clock: the measured seconds of the same seed's RMP run, at least one validation
        timed = results[f"autobot_ego-motion-scratch_time-seed{seed}"]["compute"]
        assert timed["unit"] == "minutes" and timed["matched_to"].endswith(f"(autobot_ego-motion-rmp-seed{seed})")
        assert abs(timed["stages"]["scratch"]["budget"] * 60 - rmp["total_seconds"]) < 1e-6
        assert timed["stages"]["scratch"]["steps"] >= study.budget.validate_every


def test_a_rerun_skips_runs_whose_json_exists(quick_motion, synthetic_root, monkeypatch, capsys):
    out, _ = quick_motion
    folder = out / "results" / "motion"
    before = {path.name: path.stat().st_mtime_ns for path in folder.glob("*.json")}

    def refuse(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(runner, "execute", refuse)
    assert main(["experiment", "motion", "--quick", "--data", str(synthetic_root), "--out", str(out), *ONLY]) == 0
    assert f"ran 0, skipped {len(RUNS)}" in capsys.readouterr().out
    assert {path.name: path.stat().st_mtime_ns for path in folder.glob("*.json")} == before
    assert main(["experiment", "motion", "--quick", "--out", str(out), "--list", *ONLY]) == 0
    listed = capsys.readouterr().out
    assert listed.count("done  autobot_ego") == len(RUNS)
    assert "autobot_ego-motion-rmp-seed0  (pretraining autobot_ego-pointwise-r75-all-seed0: done)" in listed


def test_the_list_says_how_far_an_unfinished_stage_got(quick_motion, tmp_path):
    """A stage with a last.ckpt and no train_summary.json is listed at its step (what a rerun resumes);
    an unreadable one is named, not fatal."""
    out, _ = quick_motion
    study = load_study("motion", quick=True)
    layout = Layout(tmp_path / "results", tmp_path / "runs", tmp_path / "report")
    done = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-seed0")
    fresh = make_run({**done.fields(), "seed": 5})
    assert runner.list_stages(layout, fresh, False) == "pretraining autobot_ego-pointwise-r75-all-seed5: not started"
    source = Layout.for_study(study, out).runs / "pretrain" / done.pretrain_key / "checkpoints" / "last.ckpt"
    payload = read_checkpoint(source)
    payload["global_step"] = 7
    write_checkpoint(payload, layout.runs / "pretrain" / fresh.pretrain_key / "checkpoints" / "last.ckpt")
    (layout.runs / fresh.name / "finetune" / "checkpoints").mkdir(parents=True)
    (layout.runs / fresh.name / "finetune" / "checkpoints" / "last.ckpt").write_bytes(b"half a file")
    assert runner.list_stages(layout, fresh, False) == (
        "pretraining autobot_ego-pointwise-r75-all-seed5: at step 7; finetune: last.ckpt unreadable (CheckpointError)")
    # a finished stage committed under results/NAME/stages counts as done, and a done run lists no task stage
    shutil.copytree(source.parent.parent, layout.results / "stages" / "pretrain" / fresh.pretrain_key)
    (layout.results / "stages" / "pretrain" / fresh.pretrain_key / "train_summary.json").write_text("{}")
    assert runner.list_stages(layout, fresh, True) == "pretraining autobot_ego-pointwise-r75-all-seed5: done"


def test_quick_results_never_go_into_results(tmp_path):
    with pytest.raises(ValueError, match="never go into results"):
        Layout.for_study(load_study("motion", quick=True), Path("results") / "motion-quick")
    full = Layout.for_study(load_study("motion"))
    assert full.results == Path("results/motion") and full.runs == Path("runs/experiments/motion")


def test_json_is_written_atomically(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    write_json(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}

    class Unserialisable:
        pass

    with pytest.raises(TypeError):
        write_json(path, {"a": Unserialisable()})
    assert json.loads(path.read_text()) == {"a": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


def test_constant_velocity_is_scored_on_the_models_own_agents(synthetic_root):
    """The baseline of a run is scored on the agents its model is scored on: the focal agent for the
    per-agent models (AutoBot-Ego, HiVT), eval.agents for the joint one (HiVT was once read against
    every scored agent while the model was scored on the focal one)."""
    from rmp.training.config import load_config, to_dict
    from rmp.training.modules import scored_agents

    counts = {}
    for name, expected in (("hivt64", "focal"), ("autobot_ego", "focal"), ("autobot_joint", "scored")):
        config = to_dict(load_config([f"sumo/{name}/scratch.yaml"], [f"data.root={synthetic_root}"]))
        assert scored_agents(config) == expected
        figures = runner.constant_velocity_figures(config, synthetic_root, "test")
        assert figures["agents"] == expected
        counts[name] = figures["argoverse"]["num_agents"]
    assert counts["hivt64"] == counts["autobot_ego"] < counts["autobot_joint"]


def test_evaluation_runs_the_network_once_for_both_conventions(quick_motion, synthetic_root, monkeypatch):
    """The two minADE conventions score the same predictions: one network pass per run, and the
    figures equal those of a separate pass per convention."""
    from rmp.evaluation import evaluate, predictions

    out, results = quick_motion
    checkpoint = next((out / "runs" / "motion").glob("autobot_ego-motion-scratch-seed0/*/checkpoints/last.ckpt"))
    separate = {c: evaluate.evaluate_checkpoint(checkpoint, synthetic_root, "test", convention=c)["metrics"]
                for c in ("argoverse", "nuscenes")}
    passes = []
    real = predictions.collect_predictions

    def counted(*args, **kwargs):
        passes.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(predictions, "collect_predictions", counted)  # where the runner's own passes find it
    monkeypatch.setattr(evaluate, "collect_predictions", counted)  # where evaluate_checkpoint finds it
    study = load_study("motion", quick=True)
    run = next(r for r in study.runs if r.name == "autobot_ego-motion-scratch-seed0")
    from rmp.training.checkpoints import load_module

    evaluated = runner.evaluate_run(study, run, str(checkpoint), synthetic_root, load_module(checkpoint).config)
    assert len(passes) == 1
    for convention, metrics in separate.items():
        assert evaluated["metrics"][convention] == pytest.approx(metrics, rel=1e-6)
    assert evaluated["metrics"]["nuscenes"]["min_ade"] != evaluated["metrics"]["argoverse"]["min_ade"]
    # predictions of another size than the split are refused, not scored against the wrong truth
    collected = {}
    evaluate.evaluate_checkpoint(checkpoint, synthetic_root, "test", predictions=collected)
    with pytest.raises(ValueError, match="collected predictions hold 3 scenarios"):
        evaluate.evaluate_checkpoint(checkpoint, synthetic_root, "test", collected={k: v[:3] for k, v in collected.items()})


def test_another_studys_finished_training_of_the_same_config_is_used(quick_motion, synthetic_root):
    out, results = quick_motion
    studies = out / "runs"
    study = load_study("motion", quick=True)
    run = next(r for r in study.runs if r.name == "autobot_ego-motion-rmp-seed0")
    scratch = next(r for r in study.runs if r.name == "autobot_ego-motion-scratch-seed0")
    other = studies / "other"

    def config(folder: Path, *extra: str, stage: str = "pretrain", of=run, **kwargs):
        cfg = runner.stage_config(study, of, stage, synthetic_root, folder, **kwargs)
        for item in extra:  # a changed training key
            key, value = item.split("=")
            OmegaConf.update(cfg, key, float(value) if "." in value else int(value))
        return cfg

    # the pretraining, found by its key under another study
    motion_pre = studies / "motion" / "pretrain" / run.pretrain_key
    shared = runner.shared_stage(config(other / "pretrain" / run.pretrain_key), studies)
    assert shared is not None and shared["reused"]
    assert Path(shared["shared_from"]).resolve() == motion_pre.resolve()
    assert Path(shared["last"]).resolve() == (motion_pre / "checkpoints" / "last.ckpt").resolve()
    compute = runner._stage_compute(shared, OmegaConf.to_container(config(other / "pretrain" / run.pretrain_key)), study.budget.pretrain)
    assert compute["reused"] and compute["steps"] == study.budget.pretrain and "shared_from" in compute
    # a task stage, found by run and stage: the scratch run with its matched budget
    amount = results[scratch.name]["compute"]["stages"]["scratch"]["budget"]
    found = runner.shared_stage(config(other / scratch.name / "scratch", stage="scratch", of=scratch, amount=amount, limit_train=None), studies)
    assert found is not None and Path(found["run_dir"]).resolve() == (studies / "motion" / scratch.name / "scratch").resolve()
    # the same training under another run name or pretraining key (a study that spells its data root out)
    renamed = runner.shared_stage(config(other / f"{scratch.name}-bench_x" / "scratch", stage="scratch", of=scratch, amount=amount,
                                         limit_train=None), studies)
    assert renamed is not None and Path(renamed["run_dir"]).resolve() == (studies / "motion" / scratch.name / "scratch").resolve()
    key = runner.shared_stage(config(other / "pretrain" / f"{run.pretrain_key}-bench_x"), studies)
    assert key is not None and Path(key["shared_from"]).resolve() == motion_pre.resolve()
    assert runner.shared_stage(config(other / f"{scratch.name}-bench_x" / "scratch", "seed=7", stage="scratch", of=scratch,
                                      amount=amount, limit_train=None), studies) is None
    # another seed's, mask's or budget's training is not the same training
    assert runner.shared_stage(config(other / "pretrain" / run.pretrain_key, "mask.ratio=0.5"), studies) is None
    assert runner.shared_stage(config(other / "pretrain" / run.pretrain_key, "seed=7"), studies) is None
    assert runner.shared_stage(config(other / scratch.name / "scratch", stage="scratch", of=scratch, amount=amount + 1), studies) is None
    # the run's own folder decides once it holds anything
    own = other / "pretrain" / run.pretrain_key
    own.mkdir(parents=True)
    (own / "config.yaml").write_text("seed: 0\n")
    try:
        assert runner.shared_stage(config(own), studies) is None
    finally:
        shutil.rmtree(other)


def test_finished_stages_are_kept_slim_and_serve_a_fresh_clone(quick_motion, synthetic_root, tmp_path):
    from rmp.training.checkpoints import read_checkpoint

    out, results = quick_motion
    kept = out / "results" / "motion" / "stages"
    pretraining = kept / "pretrain" / "autobot_ego-pointwise-r75-all-seed0"
    assert (pretraining / "train_summary.json").exists() and (pretraining / "config.yaml").exists()
    slim = read_checkpoint(pretraining / "checkpoints" / "last.ckpt")
    assert "optimizer_states" not in slim and slim["state_dict"]
    assert (kept / "autobot_ego-motion-rmp-seed0" / "finetune" / "checkpoints" / "last.ckpt").exists()
    # a later session: the committed results and stages, no run folders; a run whose JSON is gone is
    # evaluated again from its kept stages, nothing trained
    clone = tmp_path / "clone"
    shutil.copytree(out / "results", clone / "results")
    name = "autobot_ego-motion-rmp-seed0"
    (clone / "results" / "motion" / f"{name}.json").unlink()
    assert main(["experiment", "motion", "--quick", "--data", str(synthetic_root), "--out", str(clone), "--only", name]) == 0
    again = json.loads((clone / "results" / "motion" / f"{name}.json").read_text())
    assert all(stage["reused"] for stage in again["compute"]["stages"].values())
    assert again["metrics"] == results[name]["metrics"]
    restored = json.loads((clone / "runs" / "motion" / "pretrain" / "autobot_ego-pointwise-r75-all-seed0" / "train_summary.json").read_text())
    assert restored["restored_from"].endswith("stages/pretrain/autobot_ego-pointwise-r75-all-seed0")


def test_an_unfinished_stage_is_kept_whole_and_resumed_on_a_fresh_machine(quick_motion, synthetic_root, tmp_path, capsys):
    """``--keep-unfinished`` copies an interrupted stage (full last.ckpt, no summary) into the committed
    stages; a clone holding only results/ restores it and resumes it instead of training anew."""
    out, results = quick_motion
    name = "autobot_ego-motion-scratch-seed1"
    clone = tmp_path / "clone"
    shutil.copytree(out / "results", clone / "results")
    shutil.copytree(out / "runs", clone / "runs")
    (clone / "results" / "motion" / f"{name}.json").unlink()
    shutil.rmtree(clone / "results" / "motion" / "stages" / name)
    (clone / "runs" / "motion" / name / "scratch" / "train_summary.json").unlink()  # as if stopped by SIGTERM
    assert main(["experiment", "motion", "--quick", "--out", str(clone), "--keep-unfinished"]) == 0
    kept = clone / "results" / "motion" / "stages" / name / "scratch" / runner.PARTIAL
    assert f"kept {name}/scratch at step" in capsys.readouterr().out
    assert "optimizer_states" in read_checkpoint(kept / "checkpoints" / "last.ckpt")  # whole: it resumes
    assert not (kept.parent / "train_summary.json").exists()
    shutil.rmtree(clone / "runs")  # another machine: the committed files only
    assert main(["experiment", "motion", "--quick", "--out", str(clone), "--list", "--only", name]) == 0
    assert "(kept unfinished)" in capsys.readouterr().out
    assert main(["experiment", "motion", "--quick", "--data", str(synthetic_root), "--out", str(clone), "--only", name]) == 0
    again = json.loads((clone / "results" / "motion" / f"{name}.json").read_text())
    assert again["compute"]["stages"]["scratch"]["resumed"] and not again["compute"]["stages"]["scratch"]["reused"]
    assert again["metrics"] == results[name]["metrics"]  # the same weights, resumed at the step they stopped
    finished = clone / "results" / "motion" / "stages" / name / "scratch"
    assert (finished / "train_summary.json").exists() and not (finished / runner.PARTIAL).exists()
