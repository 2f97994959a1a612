"""Synthetic scenarios for tests and benchmarks: agents on straight and curving paths, a grid map."""

from __future__ import annotations

import numpy as np

from rmp.scenario import AgentType, PolylineType, Scenario


def random_scenario(
    seed: int,
    num_agents: int = 12,
    history_steps: int = 20,
    future_steps: int = 30,
    time_step: float = 0.1,
    num_polylines: int = 40,
    points: int = 30,
    extent: float = 60.0,
    partial: bool = True,
) -> Scenario:
    """A plausible scenario in an arbitrary source frame (offset and rotated), deterministic in ``seed``.

    Agents move at constant turn rate and speed; with ``partial`` some tracks start late or end early.
    """
    rng = np.random.default_rng(seed)
    t = history_steps + future_steps
    offset = rng.uniform(-1000, 1000, size=2)
    start = rng.uniform(-extent / 2, extent / 2, size=(num_agents, 2)) + offset
    heading0 = rng.uniform(-np.pi, np.pi, size=num_agents)
    speed = rng.uniform(0.5, 15.0, size=num_agents)
    turn = rng.normal(0.0, 0.1, size=num_agents)
    steps = np.arange(t) * time_step
    heading = heading0[:, None] + turn[:, None] * steps[None]
    # integrate positions along the heading
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None, None]
    xy = start[:, None] + np.cumsum(vel * time_step, axis=1) - vel[:, :1] * time_step
    types = rng.choice([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST], size=num_agents, p=[0.7, 0.2, 0.1])
    size = np.where(types[:, None] == AgentType.VEHICLE, [4.5, 1.9], np.where(types[:, None] == AgentType.PEDESTRIAN, [0.5, 0.5], [1.8, 0.6]))
    states = np.zeros((num_agents, t, 7), np.float32)
    states[..., 0:2] = xy
    states[..., 2] = (heading + np.pi) % (2 * np.pi) - np.pi
    states[..., 3:5] = vel
    states[..., 5:7] = size[:, None]
    valid = np.ones((num_agents, t), bool)
    if partial and num_agents > 2:
        for agent in range(2, num_agents):
            if rng.random() < 0.3:
                valid[agent, : rng.integers(1, t - 1)] = False
            if rng.random() < 0.3:
                valid[agent, rng.integers(history_steps, t) :] = False
    states[~valid] = 0.0
    lines = np.zeros((num_polylines, points, 2), np.float32)
    line_valid = np.zeros((num_polylines, points), bool)
    for i in range(num_polylines):
        length = rng.integers(2, points + 1)
        a = rng.uniform(-extent, extent, size=2) + offset
        direction = rng.uniform(-np.pi, np.pi)
        s = np.arange(length) * rng.uniform(1.0, 5.0)
        lines[i, :length] = a + np.stack([np.cos(direction) * s, np.sin(direction) * s], -1)
        line_valid[i, :length] = True
    return Scenario(
        scenario_id=f"synthetic-{seed}",
        source="synthetic",
        states=states,
        valid=valid,
        agent_type=types.astype(np.int8),
        track_ids=np.array([f"track-{i}" for i in range(num_agents)]),
        ego_index=1 if num_agents > 1 else 0,
        focal_index=0,
        scored=valid[:, history_steps - 1] & valid[:, history_steps:].all(axis=1),
        history_steps=history_steps,
        future_steps=future_steps,
        time_step=time_step,
        map_points=lines,
        map_valid=line_valid,
        map_type=rng.choice([PolylineType.LANE_CENTERLINE, PolylineType.LANE_BOUNDARY, PolylineType.CROSSWALK], size=num_polylines).astype(np.int8),
    )


def synthetic_items(seed: int, count: int) -> list[int]:
    """Work items for ``write_cache``: one seed per scenario."""
    return list(range(seed, seed + count))


def convert_synthetic(item: int, **kwargs) -> list[Scenario]:
    """``write_cache`` convert function for synthetic scenarios (picklable, top level)."""
    return [random_scenario(int(item), **kwargs)]
