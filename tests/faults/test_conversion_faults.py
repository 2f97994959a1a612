"""Faults 9, 11, 12, 13 of issue 13: Ctrl-C with workers, empty results, bad arguments, leftovers."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from rmp.cli import main
from rmp.data.cache import CacheConfig, CacheError, write_cache
from rmp.data.synthetic import convert_synthetic
from rmp.training.commands import fit
from rmp.training.config import load_config
from tests.faults.helpers import tiny

SLOW_CONVERSION = textwrap.dedent(
    """
    import sys, time
    from rmp.data.cache import write_cache
    from rmp.data.synthetic import convert_synthetic
    from tests.faults.test_conversion_faults import slow_convert
    print("started", flush=True)
    write_cache(sys.argv[1], list(range(40)), slow_convert, source="synthetic", split="train", time_step=0.1,
                history_steps=20, future_steps=30, items_per_shard=1, workers=2, progress=False)
    """
)


def slow_convert(item):
    time.sleep(0.5)
    return convert_synthetic(item)


@pytest.mark.slow
def test_9_ctrl_c_with_two_workers_stops_within_seconds(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    process = subprocess.Popen([sys.executable, "-c", SLOW_CONVERSION, str(tmp_path / "out")], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert process.stdout.readline().strip() == "started"
    time.sleep(2.0)
    sent = time.perf_counter()
    os.killpg(process.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    process.wait(timeout=30)
    waited = time.perf_counter() - sent
    assert process.returncode != 0 and waited < 5.0, (waited, process.stderr.read()[-2000:])
    done = len(list((tmp_path / "out").glob("shard_*")))
    assert done < 20  # the queue (40 shards, 20 s of work) was dropped
    summary = write_cache(tmp_path / "out", list(range(40)), convert_synthetic, source="synthetic", split="train",
                          time_step=0.1, history_steps=20, future_steps=30, items_per_shard=1, workers=1, progress=False)
    assert summary.count == 40 and summary.resumed_shards == done


def test_11_evaluating_an_empty_split_is_a_clear_error(synthetic_root, tmp_path, capsys):
    run = fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, tmp_path / "run", "trainer.max_epochs=1")))
    root = tmp_path / "data"
    write_cache(root / "test", [], convert_synthetic, source="synthetic", split="test", time_step=0.1, history_steps=20,
                future_steps=30, progress=False)
    assert main(["evaluate", run["best"], "--data", str(root)]) == 1
    assert "holds no scenarios" in capsys.readouterr().err


def test_12_bad_counts_are_refused_before_work(tmp_path):
    arguments = dict(source="synthetic", split="train", time_step=0.1, history_steps=20, future_steps=30, progress=False)
    with pytest.raises(ValueError, match="workers must be >= 1, got -3"):
        write_cache(tmp_path / "a", [0], convert_synthetic, workers=-3, **arguments)
    with pytest.raises(ValueError, match="max_agents"):
        write_cache(tmp_path / "b", [0], convert_synthetic, config=CacheConfig(max_agents=0), **arguments)
    assert main(["data", "sumo", str(tmp_path / "c"), "--max-agents", "0"]) == 1
    assert main(["data", "sumo", str(tmp_path / "c"), "--workers", "-3"]) == 1
    assert not (tmp_path / "c").exists()


def test_13_two_conversions_into_one_folder_the_second_is_refused(tmp_path):
    from rmp.data.cache import _folder_lock

    with _folder_lock(tmp_path):
        with pytest.raises(CacheError, match=f"another conversion \\(pid {os.getpid()}\\) is writing"):
            write_cache(tmp_path, [0], convert_synthetic, source="synthetic", split="train", time_step=0.1,
                        history_steps=20, future_steps=30, progress=False)
    summary = write_cache(tmp_path, [0], convert_synthetic, source="synthetic", split="train", time_step=0.1,
                          history_steps=20, future_steps=30, progress=False)
    assert summary.count == 1


def test_13_checkpoint_temp_files_of_a_killed_save_are_removed_on_the_next_run(synthetic_root, tmp_path):
    run = tmp_path / "run"
    stale = run / "checkpoints" / ".last.ckpt.tmp-99999"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"0" * 1000)
    fit(load_config(["sumo/autobot_joint/scratch.yaml"], tiny(synthetic_root, run, "trainer.max_epochs=1")))
    assert not stale.exists() and (run / "checkpoints" / "last.ckpt").exists()
