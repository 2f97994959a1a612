"""The occlusion labeller: agent-steps labelled per second, and agreement with exact line of sight.

Speed, on a synthetic scene of 20 agents (ego included) over 110 steps (11 s at 10 Hz), default
field of view (10 m behind, 50 m ahead, 35 m to each side; 1 m cells for the grid)::

    python benchmarks/occlusion_labeling.py [--method geometry|grid] [--agents 20] [--steps 110] [--repeats 20]

Agreement with the sampling oracle of ``tests/test_occlusion_geometry.py`` (labels from the ego that
``rmp label-occlusion`` would draw; computed in memory, the cache is only read), both methods::

    python benchmarks/occlusion_labeling.py --cache data/sumo/test --oracle [--scenarios 300]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from rmp.occlusion import METHODS, OCCLUDED, UNKNOWN, VISIBLE, OcclusionConfig, label_row, label_visibility, ray_table
from rmp.scenario import NUM_FEATURES, AgentType, HEADING, LENGTH, VX, VY, WIDTH, X, Y


def synthetic_scene(agents: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agents on straight lines around an ego at the origin: states [N, T, F], valid [N, T], types [N]."""
    rng = np.random.default_rng(seed)
    time_step = 0.1
    start = rng.uniform([-15.0, -30.0], [55.0, 30.0], size=(agents, 2))  # metres
    start[0] = 0.0
    heading = rng.uniform(-np.pi, np.pi, size=agents)
    heading[0] = 0.0
    speed = rng.uniform(0.0, 12.0, size=agents)  # m/s
    agent_type = rng.choice([int(AgentType.VEHICLE)] * 3 + [int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)], size=agents)
    agent_type[0] = int(AgentType.VEHICLE)
    seconds = np.arange(steps) * time_step
    velocity = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [N, 2]
    states = np.zeros((agents, steps, NUM_FEATURES), np.float32)
    states[..., [X, Y]] = start[:, None] + velocity[:, None] * seconds[None, :, None]
    states[..., HEADING] = heading[:, None]
    states[..., [VX, VY]] = velocity[:, None]
    sizes = np.where((agent_type == int(AgentType.VEHICLE))[:, None], [4.5, 1.8], [0.6, 0.6])
    states[..., LENGTH] = sizes[:, None, 0]
    states[..., WIDTH] = sizes[:, None, 1]
    valid = np.ones((agents, steps), dtype=bool)
    return states, valid, agent_type


def speed(args: argparse.Namespace) -> None:
    config = OcclusionConfig(cell_size=args.cell_size, method=args.method)
    if args.method == "grid":
        table = ray_table(config)  # traced once per grid, outside the timing like any warm run
        what = f"grid of {config.shape[0]}x{config.shape[1]} cells of {config.cell_size} m, {table.num_rays} rays"
    else:
        what = "exact line of sight"
    states, valid, agent_type = synthetic_scene(args.agents, args.steps)
    labels = label_visibility(states, valid, agent_type, 0, config)  # warm-up
    started = time.perf_counter()
    for _ in range(args.repeats):
        labels = label_visibility(states, valid, agent_type, 0, config)
    seconds = time.perf_counter() - started
    agent_steps = int(valid.sum()) * args.repeats
    counts = {name: int((labels == value).sum()) for name, value in (("visible", 1), ("occluded", 0), ("out_of_view", 2))}
    print(f"{args.method}: {what}, {args.agents} agents x {args.steps} steps; labels of the last run: {counts}")
    print(f"{agent_steps / seconds:,.0f} agent-steps labelled per second ({seconds / args.repeats * 1e3:.1f} ms per scene)")


def agreement(args: argparse.Namespace) -> None:
    """Both methods against the oracle on ``--scenarios`` rows spread evenly over ``--cache``."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the oracle lives with the tests
    from test_occlusion_geometry import oracle_labels

    from rmp.data.cache import ScenarioCache

    cache = ScenarioCache(args.cache)
    rows = np.unique(np.linspace(0, len(cache) - 1, min(args.scenarios, len(cache))).astype(int))
    agree = {method: 0 for method in METHODS}
    hidden_in_clear_view = {method: 0 for method in METHODS}  # labelled occluded, >= 0.5 m of outline in clear view
    seen_by_oracle_only = {method: 0 for method in METHODS}
    total = 0
    for index in rows.tolist():
        row = cache[index]
        labels = {}
        for method in METHODS:
            labels[method], ego, _ = label_row(row, index, None, args.seed, OcclusionConfig(cell_size=args.cell_size, method=method))
        valid = np.asarray(row["valid"], dtype=bool)
        expected, clear = oracle_labels(np.asarray(row["states"]), valid, np.asarray(row["agent_type"]), ego)
        others = valid & (expected != UNKNOWN)
        others[ego] = False
        total += int(others.sum())
        for method in METHODS:
            agree[method] += int((labels[method] == expected)[others].sum())
            hidden_in_clear_view[method] += int(((labels[method] == OCCLUDED) & (clear >= 0.5) & others).sum())
            seen_by_oracle_only[method] += int(((labels[method] == OCCLUDED) & (expected == VISIBLE) & others).sum())
    print(f"{args.cache}: {len(rows)} scenarios, {total:,} agent-steps (ego excluded)")
    for method in METHODS:
        print(
            f"{method:>8}: agrees with the oracle on {100 * agree[method] / max(total, 1):.2f} % "
            f"({total - agree[method]} differ, {seen_by_oracle_only[method]} of them occluded but seen by the oracle; "
            f"{hidden_in_clear_view[method]} occluded with >= 0.5 m of outline in clear view)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", choices=METHODS, default="geometry")
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--steps", type=int, default=110)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--cell-size", type=float, default=1.0)
    parser.add_argument("--cache", default=None, help="a scenario cache, for --oracle")
    parser.add_argument("--oracle", action="store_true", help="agreement of both methods with the oracle on --cache")
    parser.add_argument("--scenarios", type=int, default=300, help="rows of --cache to check, spread evenly (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random ego, as rmp label-occlusion (default %(default)s)")
    args = parser.parse_args()
    if args.oracle:
        if args.cache is None:
            parser.error("--oracle needs --cache")
        agreement(args)
    else:
        speed(args)


if __name__ == "__main__":
    main()
