"""``rmp plot predictions``: history, ground truth and the K predicted futures (RMP paper, Fig. 6).

For a conditional-prediction model the ego's given future is drawn as well, so the figure shows
how the predictions react to the ego's plan.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.lines import Line2D

from rmp.data.loader import ScenarioDataset
from rmp.plots.common import EGO_COLOR, FOCAL_COLOR, draw_box, draw_map, finish, view_limits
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
        "agents": module.evaluation_agents(batch)[0].numpy(),
    }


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
    result = predict_scene(module, dataset, index)
    conditional = config["mask"]["task"] == "conditional"
    fig, ax = plt.subplots(figsize=(7, 7))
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
    ax.legend(handles=handles, loc="upper right", fontsize=7)
    stage = config["stage"]
    finish(fig, ax, out, f"{config['model']['name']} ({stage}, task {config['mask']['task']}), {split} #{index}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a finetune or scratch checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="data root with train/val/test caches")
    parser.add_argument("--split", default="test")
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)


def run(args: argparse.Namespace) -> int:
    out = args.out or Path(f"predictions_{args.index}.png")
    plot_predictions(args.checkpoint, args.data, args.split, args.index, out)
    print(f"wrote {out}")
    return 0
