"""Metrics of collected predictions (``rmp.evaluation.predictions.collect_predictions``): on one agent
selection, on the sets a checkpoint's task reports, and as a plain-text table."""

from __future__ import annotations

from typing import Any

import torch

from rmp.models.registry import is_joint
from rmp.metrics import build_metrics


def score_predictions(
    out: dict[str, torch.Tensor], selection: torch.Tensor, config: dict[str, Any], convention: str, joint: bool | None = None,
    time_step: float | None = None,
) -> dict[str, float]:
    """The metrics of collected predictions (``collect_predictions``) on the agents ``selection`` [B, N']
    that have a future, with the number of agents and scenarios scored; ``joint`` (default: the
    model's kind) adds the scene-level metrics, for scene-level probabilities [B, K]. ``time_step``
    (s): the grid's, needed by the ``nuscenes_keyframes`` convention."""
    chosen = selection & out["has_future"]
    if convention == "rmp_paper":  # every step of every selected agent, given cells exact (rmp.metrics)
        from rmp.metrics import paper_displacement

        values = paper_displacement(out["prediction"], out["truth"], out["valid"], out["history_valid"], out["given"], chosen)
        values["num_scenarios"] = int(chosen.any(dim=1).sum())
        return values
    if convention == "nuscenes_keyframes":  # an agent counts where a keyframe of its future is valid
        from rmp.metrics import keyframe_steps

        steps = keyframe_steps(time_step if time_step is not None else float("nan"), out["valid"].shape[-1])
        chosen = chosen & out["valid"].index_select(-1, steps).any(-1)
    joint = is_joint(config["model"]["name"]) if joint is None else joint
    metrics = build_metrics(k=int(config["model"]["num_modes"]), convention=convention, joint=joint,
                            miss_threshold=float(config["eval"]["miss_threshold"]), prefix="",
                            time_step=time_step, future_steps=out["valid"].shape[-1])
    metrics.update(out["prediction"], out["probabilities"], out["truth"], out["valid"], chosen)
    values = {name: float(value) for name, value in metrics.compute().items()}
    values["nonfinite"] = int(values["nonfinite"])  # a count (rmp.metrics.NonFinite)
    values["num_agents"] = int(chosen.sum())
    values["num_scenarios"] = int(chosen.any(dim=1).sum())
    return values


def metric_sets(out: dict[str, torch.Tensor], config: dict[str, Any], time_step: float, joint: bool | None = None) -> dict[str, Any]:
    """The metrics ``rmp evaluate`` reports for a checkpoint's config, under its convention:
    ``metrics`` on the agents the evaluation selects (``out["agents"]``); under the ``occlusion`` task
    also ``metrics_occluded_agents`` (those occluded at one or more history steps) and
    ``metrics_all_agents`` (every agent with a future). ``joint`` as in ``score_predictions``."""

    def score(selection: torch.Tensor) -> dict[str, float]:
        return score_predictions(out, selection, config, config["eval"]["convention"], joint=joint, time_step=time_step)

    sets = {"metrics": score(out["agents"])}
    if config["mask"]["task"] == "occlusion":
        occluded = out["occluded_in_history"] & out["has_future"]
        sets["metrics_occluded_agents"] = score(occluded)
        sets["metrics_all_agents"] = score(out["has_future"])
    return sets


def format_table(rows: dict[str, dict[str, float]], keys: list[str] | None = None) -> str:
    """A plain-text table: one row per run, one column per metric."""
    keys = keys or sorted({k for r in rows.values() for k in r})
    width = max([len(n) for n in rows] + [8])
    lines = [f"{'':<{width}}  " + "  ".join(f"{k:>12}" for k in keys)]
    for name, values in rows.items():
        cells = []
        for key in keys:
            value = values.get(key)
            cells.append(f"{value:>12.4f}" if isinstance(value, float) else f"{str(value) if value is not None else '-':>12}")
        lines.append(f"{name:<{width}}  " + "  ".join(cells))
    return "\n".join(lines)
