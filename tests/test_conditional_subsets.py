"""The agent sets of the conditional study on hand-built scenes: the map-free follower rule of the real
datasets (``geometric_followers``), and ``subset_masks`` with and without the simulator's labels."""

from __future__ import annotations

import math

import pytest
import torch

from rmp.evaluation.conditional import geometric_followers, path_distance, subset_masks
from rmp.scenario import FEATURES, HEADING, LENGTH, WIDTH, X, Y, AgentType

CAR, BIKE, WALKER = int(AgentType.VEHICLE), int(AgentType.CYCLIST), int(AgentType.PEDESTRIAN)


def scene(agents: list[tuple[float, float, float, int]], history: int = 3, future: int = 2):
    """One scene whose agents stand still at (x, y, heading) of the given type, 4.5 m long."""
    n, steps = len(agents), history + future
    states = torch.zeros(1, n, steps, len(FEATURES))
    for row, (x, y, heading, _) in enumerate(agents):
        states[0, row, :, X], states[0, row, :, Y], states[0, row, :, HEADING] = x, y, heading
        states[0, row, :, LENGTH], states[0, row, :, WIDTH] = 4.5, 1.8
    valid = torch.ones(1, n, steps, dtype=torch.bool)
    kinds = torch.tensor([[kind for *_, kind in agents]])
    return states, valid, kinds, torch.tensor([history])


def test_followers_on_a_straight_road():
    agents = [(-12.0, 0.3, 0.0, CAR),     # 0 the focal: behind the ego, in its lane, 7.5 m gap: follows
              (0.0, 0.0, 0.0, CAR),       # 1 the ego, heading +x
              (-20.0, 3.5, 0.0, CAR),     # 2 the next lane over
              (10.0, 0.0, 0.0, CAR),      # 3 ahead of the ego
              (-10.0, 0.0, math.pi, CAR),  # 4 behind, facing the other way
              (-8.0, 0.5, 0.0, WALKER),   # 5 a pedestrian behind it
              (-36.0, 0.0, 0.0, CAR),     # 6 front 31.5 m from the ego's rear: too far
              (-34.0, -1.0, 0.0, BIKE),   # 7 a cyclist, front 29.5 m back, 1 m across: follows
              (-6.0, 0.0, 0.6, CAR)]      # 8 turning off at 34 degrees
    states, valid, kinds, history = scene(agents)
    follows = geometric_followers(states, valid, kinds, torch.tensor([1]), history)
    assert follows[0].tolist() == [True, False, False, False, False, False, False, True, False]
    valid[0, 0, history - 1] = False  # unseen at the last history step: nobody can tell
    assert not geometric_followers(states, valid, kinds, torch.tensor([1]), history)[0, 0]


def test_a_follower_on_a_bend_stays_on_the_ego_line():
    """Two cars 20 m apart on one lane of radius 40 m, and one on the lane outside it: straight
    across from the ego the in-lane follower sits 4.9 m off, along the chord it sits on the line."""
    radius, arc = 40.0, 20.0

    def on_circle(r: float, angle: float) -> tuple[float, float, float, int]:
        return r * math.sin(angle), radius - r * math.cos(angle), angle, CAR  # heading: the tangent, turning left

    ego = on_circle(radius, 0.0)
    follower = on_circle(radius, -arc / radius)
    outer = on_circle(radius + 3.5, -arc / radius)
    states, valid, kinds, history = scene([follower, ego, outer])
    assert abs(follower[1] - ego[1]) > 4.5  # off the line straight behind the ego
    assert geometric_followers(states, valid, kinds, torch.tensor([1]), history)[0].tolist() == [True, False, False]


def test_subsets_read_the_simulator_labels_where_the_cache_has_them():
    agents = [(-12.0, 0.3, 0.0, CAR), (0.0, 0.0, 0.0, CAR), (-20.0, 3.5, 0.0, CAR), (5.0, 8.0, 1.0, CAR)]
    states, valid, kinds, history = scene(agents)
    truth = states[:, :, history:, :2]
    batch = {"agent_states": states, "agent_valid": valid, "agent_type": kinds, "history_steps": history,
             "ego_index": torch.tensor([1])}
    out = {"truth": truth, "valid": valid[:, :, history:], "agents": torch.ones(1, 4, dtype=torch.bool),
           "has_future": torch.ones(1, 4, dtype=torch.bool)}
    masks = {name: mask[0].tolist() for name, mask in subset_masks(out, batch).items()}
    assert masks["all"] == [True, False, True, True]  # the ego is never scored
    assert masks["followers"] == [True, False, False, False]  # the geometric rule
    assert masks["near_path"] == [False, False, False, True]  # 12.0, 20.3 and 9.4 m from the ego's path
    assert masks["influenced"] == [True, False, False, True]
    distance = path_distance(truth, out["valid"], torch.tensor([1]))[0]
    assert distance.tolist() == pytest.approx([math.hypot(12.0, 0.3), 0.0, math.hypot(20.0, 3.5), math.hypot(5.0, 8.0)])
    labelled = {**batch, "follows_ego": torch.tensor([[False, False, True, False]])}  # the simulator knows better
    masks = {name: mask[0].tolist() for name, mask in subset_masks(out, labelled).items()}
    assert masks["followers"] == [False, False, True, False] and masks["influenced"] == [False, False, True, True]


def test_the_constant_velocity_plan_changes_only_the_ego_future():
    from rmp.evaluation.conditional import constant_velocity_plan
    from rmp.scenario import VX, VY

    states, valid, kinds, history = scene([(-12.0, 0.3, 0.0, CAR), (0.0, 0.0, 0.0, CAR), (5.0, 8.0, 1.0, CAR)])
    states[0, 1, :, VX], states[0, 1, :, VY] = 4.0, -2.0
    states[0, 1, history:, X] = torch.tensor([9.0, 7.0])  # the true plan brakes hard
    valid[0, 1, -1] = False
    batch = {"agent_states": states, "agent_valid": valid, "history_steps": history, "ego_index": torch.tensor([1])}
    plan = constant_velocity_plan(batch, time_step=0.5)
    ego = plan["agent_states"][0, 1]
    assert ego[3:, X].tolist() == pytest.approx([2.0, 4.0]) and ego[3:, Y].tolist() == pytest.approx([-1.0, -2.0])
    assert ego[3:, HEADING].tolist() == [0.0, 0.0] and plan["agent_valid"][0, 1].all()
    assert torch.equal(plan["agent_states"][0, [0, 2]], states[0, [0, 2]]) and torch.equal(plan["agent_states"][0, 1, :3], states[0, 1, :3])
    assert states[0, 1, 3, X] == 9.0 and not valid[0, 1, -1]  # the batch itself is left as it was
