"""Small shared pieces of the fault-injection tests: a tiny training config and a stage whose loss
or signal is injected at a chosen step."""

from __future__ import annotations

import shutil
from pathlib import Path

TINY = [
    "model.hidden_dim=16", "model.num_heads=2", "model.feedforward_dim=32", "model.dropout=0.0",
    "data.max_agents=4", "data.max_polylines=8", "data.batch_size=16", "data.eval_batch_size=32", "data.workers=0",
    "data.limit_train=48", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
    "trainer.log_every_n_steps=1", "trainer.limit_val_batches=1", "optim.milestones=[1]",
]


def tiny(root, run_dir, *extra) -> list[str]:
    return TINY + [f"data.root={root}", f"run_dir={run_dir}"] + list(extra)


def copy_root(root: Path, into: Path) -> Path:
    shutil.copytree(root, into)
    return into
