"""Learning curves from the CSV logs of one or more runs."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

import rmp.plots.common  # noqa: F401  (selects the Agg backend)


def read_metric(run_dir: Path, metric: str) -> pd.DataFrame:
    """Rows of ``metric`` from the CSV logs of a run, every (re)start in order (columns step, epoch, value)."""
    paths = sorted((Path(run_dir) / "logs" / "csv").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1]))
    if not paths:
        raise FileNotFoundError(f"{run_dir}: no CSV logs (logs/csv/version_*/metrics.csv) in this run folder")
    frames = [pd.read_csv(path) for path in paths]
    rows = [f[["step", "epoch", metric]].dropna(subset=[metric]) for f in frames if metric in f]
    if not rows:
        return pd.DataFrame(columns=["step", "epoch", "value"])
    return pd.concat(rows).rename(columns={metric: "value"})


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
