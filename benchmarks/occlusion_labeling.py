"""Throughput of the occlusion labeller: agent-steps labelled per second.

A synthetic scene of 20 agents (ego included) over 110 steps (11 s at 10 Hz) on the default grid
(1 m cells, 10 m behind to 50 m ahead, 35 m to each side)::

    python benchmarks/occlusion_labeling.py [--agents 20] [--steps 110] [--repeats 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rmp.occlusion import OcclusionConfig, label_visibility, ray_table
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--steps", type=int, default=110)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--cell-size", type=float, default=1.0)
    args = parser.parse_args()
    config = OcclusionConfig(cell_size=args.cell_size)
    table = ray_table(config)  # traced once per grid, outside the timing like any warm run
    states, valid, agent_type = synthetic_scene(args.agents, args.steps)
    labels = label_visibility(states, valid, agent_type, 0, config)  # warm-up
    started = time.perf_counter()
    for _ in range(args.repeats):
        labels = label_visibility(states, valid, agent_type, 0, config)
    seconds = time.perf_counter() - started
    agent_steps = int(valid.sum()) * args.repeats
    counts = {name: int((labels == value).sum()) for name, value in (("visible", 1), ("occluded", 0), ("out_of_view", 2))}
    print(f"grid {config.shape[0]}x{config.shape[1]} cells of {config.cell_size} m, {table.num_rays} rays, "
          f"{args.agents} agents x {args.steps} steps; labels of the last run: {counts}")
    print(f"{agent_steps / seconds:,.0f} agent-steps labelled per second "
          f"({seconds / args.repeats * 1e3:.1f} ms per scene)")


if __name__ == "__main__":
    main()
