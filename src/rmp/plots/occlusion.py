"""Figure of one step's occlusion grid, in the ego's frame (after Itkina et al., ICRA 2022, Fig. 5).

Cells: occupied (dark), seen free (white), hidden (grey). Boxes: the ego (green), visible agents
(blue), occluded agents (red), agents outside the grid (not drawn; counted in the title).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rmp.occlusion import (
    OCCLUDED,
    OUT_OF_VIEW,
    VISIBLE,
    OcclusionConfig,
    scenario_rng,
    add_config_arguments,
    choose_ego,
    config_from_args,
    occlusion_grids,
)

SEEN_COLOUR = "#ffffff"
HIDDEN_COLOUR = "#9e9e9e"
OCCUPIED_COLOUR = "#303030"
EGO_COLOUR = "#2e7d32"
VISIBLE_COLOUR = "#1565c0"
OCCLUDED_COLOUR = "#d32f2f"


def _box_corners(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """[4, 2] corners (metres) of an oriented box."""
    cos, sin = np.cos(heading), np.sin(heading)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64) * [length / 2, width / 2]
    return local @ np.array([[cos, sin], [-sin, cos]]) + [x, y]


def plot_occlusion(
    cache_path: str | Path,
    index: int,
    step: int,
    out_png: str | Path,
    config: OcclusionConfig = OcclusionConfig(),
    ego: int | None = None,
    seed: int = 0,
) -> Path:
    """Draw scenario ``index`` of a cache at ``step`` and save it to ``out_png``.

    The ego is ``ego`` when given, else the cache's stored ``occlusion_ego`` (from
    ``rmp label-occlusion``), else the one ``label_cache`` would draw with ``seed``. Labels are
    recomputed with ``config``, so the figure always matches the grid drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch, Polygon

    from rmp.data.cache import ScenarioCache

    cache = ScenarioCache(cache_path)
    row = cache[index]
    index %= len(cache)
    valid = np.asarray(row["valid"], dtype=bool)
    agent_type = np.asarray(row["agent_type"])
    states = np.asarray(row["states"])
    if not 0 <= step < valid.shape[1]:
        raise ValueError(f"step {step} out of range for {valid.shape[1]} steps")
    if ego is None and "occlusion_ego" in row:
        ego = int(row["occlusion_ego"])
    chosen = choose_ego(valid, agent_type, ego, scenario_rng(seed, index), fallback=int(row["ego_index"]))
    if not valid[chosen, step]:
        raise ValueError(f"the ego (agent {chosen}) is not valid at step {step} of scenario {index}")
    labels, grids = occlusion_grids(states, valid, agent_type, chosen, [step], config)

    # 0 hidden, 1 seen, 2 occupied; imshow wants [rows = y, columns = x]
    image = np.where(grids.occupied[0], 2, np.where(grids.seen[0], 1, 0)).T
    lx, ly = config.lower
    extent = (lx, lx + config.shape[0] * config.cell_size, ly, ly + config.shape[1] * config.cell_size)
    figure, axes = plt.subplots(figsize=(7.5, 8.0), dpi=120)
    axes.imshow(
        image,
        origin="lower",
        extent=extent,
        cmap=ListedColormap([HIDDEN_COLOUR, SEEN_COLOUR, OCCUPIED_COLOUR]),
        vmin=0,
        vmax=2,
        interpolation="nearest",
    )
    if config.cell_size >= 0.5:  # faint cell lines, only where they stay readable
        xs = np.arange(extent[0], extent[1] + 1e-9, config.cell_size)
        ys = np.arange(extent[2], extent[3] + 1e-9, config.cell_size)
        axes.vlines(xs, extent[2], extent[3], colors="#bdbdbd", linewidth=0.2)
        axes.hlines(ys, extent[0], extent[1], colors="#bdbdbd", linewidth=0.2)
    column = labels[:, step]
    colours = {VISIBLE: VISIBLE_COLOUR, OCCLUDED: OCCLUDED_COLOUR}
    for agent in np.flatnonzero(valid[:, step]):
        label = int(column[agent])
        if agent != chosen and label not in colours:
            continue
        x, y, heading, length, width = grids.boxes[agent, 0]
        colour = EGO_COLOUR if agent == chosen else colours[label]
        axes.add_patch(
            Polygon(_box_corners(x, y, heading, length, width), closed=True, facecolor=colour, edgecolor="black", linewidth=0.8, alpha=0.85, zorder=3)
        )
        if agent != chosen:
            axes.annotate(str(agent), (x, y), color="black", fontsize=7, ha="center", va="center", zorder=4)
    axes.annotate("", xy=(4.0, 0.0), xytext=(0.0, 0.0), arrowprops=dict(arrowstyle="->", color="white", lw=1.5), zorder=5)
    axes.set_xlim(extent[0], extent[1])
    axes.set_ylim(extent[2], extent[3])
    axes.set_aspect("equal")
    axes.set_xlabel("ahead of the ego (m)")
    axes.set_ylabel("left of the ego (m)")
    counts = {value: int(((column == value) & (np.arange(len(column)) != chosen)).sum()) for value in (VISIBLE, OCCLUDED, OUT_OF_VIEW)}
    axes.set_title(
        f"{row['scenario_id']!s}  step {step}  ego = agent {chosen}\n"
        f"visible {counts[VISIBLE]}, occluded {counts[OCCLUDED]}, out of view {counts[OUT_OF_VIEW]}",
        fontsize=10,
    )
    handles = [
        Patch(facecolor=OCCUPIED_COLOUR, label="occupied cell"),
        Patch(facecolor=SEEN_COLOUR, edgecolor="#9e9e9e", label="seen free cell"),
        Patch(facecolor=HIDDEN_COLOUR, label="hidden cell"),
        Patch(facecolor=EGO_COLOUR, edgecolor="black", label="ego"),
        Patch(facecolor=VISIBLE_COLOUR, edgecolor="black", label="visible agent"),
        Patch(facecolor=OCCLUDED_COLOUR, edgecolor="black", label="occluded agent"),
    ]
    axes.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=8, frameon=False)
    figure.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rmp plot occlusion PATH --index I --step S --out FILE``."""
    parser.add_argument("path", help="scenario cache folder")
    parser.add_argument("--index", type=int, default=0, help="scenario index (default %(default)s)")
    parser.add_argument("--step", type=int, required=True, help="timestep to draw")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--ego", type=int, default=None, help="ego agent index (default: the cache's occlusion_ego, else a random vehicle)")
    parser.add_argument("--seed", type=int, default=0, help="seed for the random ego (default %(default)s)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run ``rmp plot occlusion``. Returns the exit status."""
    out = plot_occlusion(args.path, args.index, args.step, args.out, config_from_args(args), ego=args.ego, seed=args.seed)
    print(out)
    return 0
