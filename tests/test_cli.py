import json

from rmp.cli import main


def test_data_info_counts_and_histograms(synthetic_root, capsys):
    assert main(["data", "info", str(synthetic_root / "train"), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["scenarios"] == 96 and stats["history_steps"] == 20 and stats["future_steps"] == 30
    assert sum(stats["agent_types"].values()) == stats["agents"]
    assert sum(stats["track_length_histogram"].values()) == stats["agents"]
    # the root form lists every split
    assert main(["data", "info", str(synthetic_root)]) == 0
    out = capsys.readouterr().out
    assert "train" in out and "val" in out and "test" in out and "track length" in out


def test_plot_scene_writes_png(synthetic_root, tmp_path):
    out = tmp_path / "scene.png"
    assert main(["plot", "scene", str(synthetic_root / "val"), "--index", "3", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_bad_cache_gives_clear_error(tmp_path, capsys):
    assert main(["data", "info", str(tmp_path)]) == 1
    assert "no cache here" in capsys.readouterr().err


def test_help_lists_commands(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for command in ("data", "pretrain", "finetune", "evaluate", "demo", "plot", "label-occlusion"):
        assert command in out
