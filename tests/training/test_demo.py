import json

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
    for figure in ("masks_profiles.png", "masks_tasks.png", "predictions_finetuned_0.png", "val_min_fde.png"):
        assert (out / "figures" / figure).stat().st_size > 5000
    for split in ("train", "val", "test"):
        assert (data / split / "manifest.json").exists()
