"""Learning curves from the CSV logs of one or more runs."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

import rmp.plots.common  # noqa: F401  (selects the Agg backend)


def read_metric(run_dir: Path, metric: str) -> pd.DataFrame:
    """Rows of ``metric`` from ``run_dir/logs/metrics.csv`` (columns step, epoch, value)."""
    path = Path(run_dir) / "logs" / "metrics.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no CSV log in this run folder")
    frame = pd.read_csv(path)
    if metric not in frame:
        return pd.DataFrame(columns=["step", "epoch", "value"])
    rows = frame[["step", "epoch", metric]].dropna(subset=[metric])
    return rows.rename(columns={metric: "value"})


def plot_curves(runs: dict[str, Path], metric: str, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, run_dir in runs.items():
        rows = read_metric(run_dir, metric)
        if len(rows):
            ax.plot(rows["step"], rows["value"], "o-", ms=3, label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
