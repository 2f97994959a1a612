import json
from pathlib import Path

import pytest

from rmp.cli import main


@pytest.mark.slow
def test_demo_end_to_end_tiny(tmp_path, capsys):
    out, data = tmp_path / "report", tmp_path / "data"
    assert main(["demo", "--preset", "tiny", "--out", str(out), "--data", str(data), "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "finetuned (RMP)" in printed and "scratch" in printed and "min_fde" in printed
    report = json.loads((out / "report.json").read_text())
    for name in ("finetuned (RMP)", "scratch"):
        metrics = report["test"][name]["metrics"]
        assert metrics["num_agents"] > 0 and metrics["min_ade"] > 0
    # the fine-tuned run started from the pretraining checkpoint
    assert report["runs"]["pretrain"]["best"].endswith(".ckpt")
    # step budgets (the same runs on a busy machine as on an idle one): scratch gets RMP's total
    assert report["budget"] == {"unit": "steps", "batch_size": 32, "pretrain": 4, "finetune": 4, "scratch": 8}
    assert [report["runs"][stage]["steps"] for stage in ("pretrain", "finetune", "scratch")] == [4, 4, 8]
    # constant velocity on the same agents, and the verdict from the numbers
    assert report["constant_velocity"]["min_ade"] > 0 and report["constant_velocity"]["num_agents"] == metrics["num_agents"]
    tuned, scratch = (report["test"][name]["metrics"]["min_ade"] for name in ("finetuned (RMP)", "scratch"))
    verdict = report["verdict"]
    assert verdict["rmp_vs_scratch_min_ade_percent"] == pytest.approx(100 * (tuned / scratch - 1))
    assert verdict["better"] == ("RMP + fine-tuning" if tuned < scratch else "scratch")
    assert verdict["text"] in printed and "docs/results.md" in verdict["text"]
    for figure in ("masks_profiles.png", "masks_tasks.png", "predictions_finetuned_0.png", "val_min_fde.png"):
        assert (out / "figures" / figure).stat().st_size > 5000
    for split in ("train", "val", "test"):
        assert (data / split / "manifest.json").exists()


def test_the_verdict_says_which_is_better_and_who_trails_constant_velocity():
    from rmp.demo import demo_verdict

    behind = demo_verdict({"min_ade": 1.389}, {"min_ade": 1.330}, {"min_ade": 1.369})
    assert behind["better"] == "scratch" and behind["rmp_vs_scratch_min_ade_percent"] == pytest.approx(100 * (1.389 / 1.330 - 1))
    assert behind["ahead_of_constant_velocity"] == {"finetuned (RMP)": False, "scratch": True}
    assert "(+4.4 %, scratch better)" in behind["text"] and "finetuned (RMP) is behind constant velocity (1.369)" in behind["text"]
    ahead = demo_verdict({"min_ade": 0.70}, {"min_ade": 0.80}, {"min_ade": 1.30})
    assert ahead["better"] == "RMP + fine-tuning" and "(-12.5 %, RMP + fine-tuning better)" in ahead["text"]
    assert "both are ahead of constant velocity" in ahead["text"]


def test_demo_budgets_are_steps():
    from rmp.cli import build_parser
    from rmp.demo import PRESETS, run_demo

    argv = ["demo", "--pretrain-steps", "50", "--finetune-steps", "30"]
    args = build_parser(argv)[0].parse_args(argv)
    assert (args.pretrain_steps, args.finetune_steps) == (50, 30)
    assert all(isinstance(p[3], int) and isinstance(p[4], int) for p in PRESETS.values())
    with pytest.raises(ValueError, match="--pretrain-steps must be a whole number of steps >= 1, got 0"):
        run_demo(Path("unused"), pretrain_steps=0)


def test_a_rerun_replaces_the_earlier_report_and_nothing_else(tmp_path):
    from rmp.demo import _clear_previous

    out = tmp_path / "report"
    (out / "pretrain").mkdir(parents=True)
    (out / "pretrain" / "config.yaml").write_text("stage: pretrain\n")
    (out / "report.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    _clear_previous(out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    other = tmp_path / "other"
    (other / "scratch").mkdir(parents=True)  # a folder of that name, not a demo run
    with pytest.raises(FileExistsError, match="not a demo report"):
        _clear_previous(other)
    assert (other / "scratch").exists()
