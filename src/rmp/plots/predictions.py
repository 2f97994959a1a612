"""``rmp plot predictions``: history, ground truth and the K predicted futures (RMP paper, Fig. 6).

For a conditional-prediction model the ego's given future is drawn as well, so the figure shows
how the predictions react to the ego's plan.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.lines import Line2D

from rmp.data.loader import ScenarioDataset
from rmp.plots.common import (
    EGO_COLOR,
    FOCAL_COLOR,
    check_index,
    draw_box,
    draw_map,
    finish,
    map_legend_handles,
    outside_legend,
    view_limits,
    wrap_title,
)
from rmp.scenario import X, Y, last_observed


@torch.no_grad()
def predict_scene(module, dataset: ScenarioDataset, index: int) -> dict[str, np.ndarray]:
    batch = dataset.__getitems__([index])
    batch = module._masked(batch, train=False)
    output = module(batch)
    prediction, probabilities, truth, valid = module.future_outputs(batch, output)
    return {
        "batch": {k: v[0].numpy() for k, v in batch.items()},
        "prediction": prediction[0].numpy(),  # [K, N', Tf, 2]
        "probabilities": probabilities[0].numpy(),  # [K]
        "agents": _evaluation_agents(module, batch, output)[0].numpy(),
    }


def _evaluation_agents(module, batch: dict[str, torch.Tensor], output: dict[str, torch.Tensor]) -> torch.Tensor:
    """The module's scored rows; newer modules also read the model output (which rows it predicted)."""
    import inspect

    if len(inspect.signature(module.evaluation_agents).parameters) >= 2:
        return module.evaluation_agents(batch, output)
    return module.evaluation_agents(batch)


def draw_predictions(ax, result: dict, history_steps: int, conditional: bool, max_agents: int = 8) -> None:
    batch = result["batch"]
    draw_map(ax, batch["map_points"], batch["map_valid"], batch["map_type"])
    states, valid = batch["agent_states"], batch["agent_valid"]
    h = history_steps
    last = last_observed(valid, h)
    ego = int(batch["ego_index"])
    order = np.argsort(-result["probabilities"])
    colors = plt.cm.viridis(np.linspace(0.1, 0.9, len(order)))
    shown_agents = np.flatnonzero(result["agents"])[:max_agents]
    for agent in np.flatnonzero(batch["agent_mask"]):
        xy = states[agent][:, [X, Y]]
        past, fut = valid[agent, :h], valid[agent, h:]
        color = EGO_COLOR if agent == ego else FOCAL_COLOR if agent in shown_agents else "#7f7f7f"
        ax.plot(xy[:h][past, 0], xy[:h][past, 1], "-", color=color, lw=1.6, zorder=5)
        if agent in shown_agents or (conditional and agent == ego):
            ax.plot(xy[h:][fut, 0], xy[h:][fut, 1], "--", color="black" if agent != ego else EGO_COLOR, lw=1.4, zorder=6)
        if last[agent] >= 0:
            draw_box(ax, states[agent, last[agent]], color, zorder=7)
    for rank, mode in enumerate(order):
        for agent in shown_agents:
            path = result["prediction"][mode, agent]
            ax.plot(path[:, 0], path[:, 1], "-", color=colors[rank], lw=1.0, alpha=0.9, zorder=4)
            ax.plot(path[-1, 0], path[-1, 1], "o", color=colors[rank], ms=2.5, zorder=4)


def plot_predictions(checkpoint: Path, data_root: Path, split: str, index: int, out: Path) -> Path:
    from rmp.training.checkpoints import load_module

    module = load_module(checkpoint).eval()
    config = module.config
    dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    index = check_index(index, len(dataset), str(dataset.cache.path))
    result = predict_scene(module, dataset, index)
    scenario_id = str(dataset.cache[index]["scenario_id"])
    conditional = config["mask"]["task"] == "conditional"
    fig, ax = plt.subplots(figsize=(8.5, 7))
    draw_predictions(ax, result, module.history_steps, conditional)
    agents = np.flatnonzero(result["agents"])
    xy = result["prediction"][:, agents].reshape(-1, 2)
    batch = result["batch"]
    observed = batch["agent_states"][..., :2][batch["agent_valid"] & batch["agent_mask"][:, None]]
    view_limits(ax, np.concatenate([xy, observed[np.linalg.norm(observed, axis=-1) < 60]]) if len(xy) else observed)
    handles = [
        Line2D([], [], color="k", ls="-", label="history"),
        Line2D([], [], color="k", ls="--", label="ground-truth future"),
        Line2D([], [], color=plt.cm.viridis(0.5), ls="-", label=f"{len(result['probabilities'])} predicted modes"),
        Line2D([], [], color=EGO_COLOR, lw=4, label="ego" + (" (future given)" if conditional else "")),
        Line2D([], [], color=FOCAL_COLOR, lw=4, label="predicted agents"),
    ]
    outside_legend(ax, handles + map_legend_handles(batch["map_type"]))
    ax.set_xlabel("x (m, scene frame: focal agent at the origin, heading +x)")
    ax.set_ylabel("y (m)")
    stage = config["stage"]
    title = wrap_title(f"{split} #{index}: {scenario_id}",
                       f"{config['model']['name']} ({stage}, task {config['mask']['task']}), "
                       f"{module.future_steps} future steps")
    finish(fig, ax, out, title)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a finetune or scratch checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="data root with train/val/test caches")
    parser.add_argument("--split", default="test")
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)


def run(args: argparse.Namespace) -> int:
    from rmp.data.cache import CacheError

    out = args.out or Path(f"predictions_{args.index}.png")
    try:
        plot_predictions(args.checkpoint, args.data, args.split, args.index, out)
    except (CacheError, ValueError, OSError) as error:
        print(f"rmp plot predictions: {error}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
