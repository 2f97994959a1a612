"""Thread defaults (``rmp.threads``): one thread for small inference batches, passive OpenMP waits."""

from __future__ import annotations

import os
import subprocess
import sys

import torch

from rmp.cli import main


def test_small_batches_run_on_one_thread_large_ones_keep_torchs_count(tmp_path, monkeypatch):
    default = torch.get_num_threads()
    seen: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", seen.append)
    missing = str(tmp_path / "missing.ckpt")  # the threads are set first; the missing checkpoint fails after
    for batch in ("1", "4", "64"):
        assert main(["predict", missing, "--data", str(tmp_path), "--batch-size", batch, "--out", str(tmp_path / "p.npz")]) == 1
    assert main(["evaluate", missing, "--data", str(tmp_path), "--batch-size", "2"]) == 1
    assert main(["predict", missing, "--data", str(tmp_path), "--batch-size", "1", "--threads", "2", "--out", str(tmp_path / "p.npz")]) == 1
    assert seen == [1, 1, default, 1, 2]


def _policy(env: dict[str, str]) -> str:
    code = ("import os, sys; from rmp.threads import set_wait_policy; effective = set_wait_policy(); "
            "import torch; print(effective, os.environ['OMP_WAIT_POLICY'])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_the_command_sets_a_passive_wait_policy_before_torch_starts():
    env = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    assert _policy(env) == "True PASSIVE"
    assert _policy(dict(env, OMP_WAIT_POLICY="ACTIVE")) == "True ACTIVE"  # a user's choice stands
    # too late once torch is imported: OpenMP has read the environment already
    code = "import torch; from rmp.threads import set_wait_policy; print(set_wait_policy())"
    late = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert late.stdout.strip() == "False"


def test_rmp_entry_point_exports_the_policy_to_its_children(tmp_path):
    """``rmp`` sets the policy in its own environment, so training and loader processes it starts inherit it."""
    env = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    code = ("import os, sys; from rmp import cli; sys.argv = ['rmp', '--version']\n"
            "try:\n    cli.main(['--version'])\nexcept SystemExit:\n    pass\nprint(os.environ.get('OMP_WAIT_POLICY'))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.stdout.strip().splitlines()[-1] == "PASSIVE", result.stderr
