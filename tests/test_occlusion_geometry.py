"""Exact line-of-sight labels against an independent geometric oracle.

The oracle knows nothing of the labeller's angular sweep: it samples points densely along each
target's outline (every ``SPACING`` metres, corners included) and tests the segment from the ego's
centre to each point against every other box's interior (Liang-Barsky clipping against the box's
four half-planes). A target is visible when one sampled point inside the field of view is reached;
its "outline in clear view" is the length of such points. Overlaps (the field of view, the ego's
box) are areas of Sutherland-Hodgman clipped polygons. The labeller is exact, so it may only differ
where the visible part of an outline is shorter than the sampling step.

``benchmarks/occlusion_labeling.py --oracle`` uses ``oracle_labels`` on real SUMO frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from rmp.occlusion import (
    OCCLUDED,
    OUT_OF_VIEW,
    UNKNOWN,
    VISIBLE,
    OcclusionConfig,
    box_sizes,
    label_visibility,
)
from rmp.scenario import HEADING, LENGTH, NUM_FEATURES, WIDTH, X, Y, AgentType

SPACING = 0.02  # metres between outline samples
_INTERIOR = 1e-9  # metres: a segment must pass this far inside a box to be blocked by it
_AREA = 1e-9  # square metres: overlaps smaller than this are touching, not overlapping


# ----------------------------------------------------------------------------- the oracle


def rectangle(centre: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """[4, 2] counter-clockwise corners of a rectangle (world metres)."""
    forward = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    return np.array(
        [
            centre + forward * length / 2 + left * width / 2,
            centre - forward * length / 2 + left * width / 2,
            centre - forward * length / 2 - left * width / 2,
            centre + forward * length / 2 - left * width / 2,
        ]
    )


def clip(polygon: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: ``polygon`` [P, 2] clipped to the convex counter-clockwise ``clipper``."""
    out = [tuple(point) for point in polygon]
    for k in range(len(clipper)):
        a, b = clipper[k], clipper[(k + 1) % len(clipper)]

        def inside(p: tuple[float, float]) -> bool:
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= 0

        def meet(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
            side_p = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
            side_q = (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0])
            share = side_p / (side_p - side_q)
            return (p[0] + share * (q[0] - p[0]), p[1] + share * (q[1] - p[1]))

        points, out = out, []
        for index, current in enumerate(points):
            previous = points[index - 1]
            if inside(current):
                if not inside(previous):
                    out.append(meet(previous, current))
                out.append(current)
            elif inside(previous):
                out.append(meet(previous, current))
        if not out:
            break
    return np.array(out).reshape(-1, 2)


def area(polygon: np.ndarray) -> float:
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def outline(corners: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Points every ``spacing`` metres (at most) along a polygon's edges, corners included: [M, 2]."""
    points = []
    for k in range(len(corners)):
        a, b = corners[k], corners[(k + 1) % len(corners)]
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        points.append(a + (b - a) * (np.arange(count) / count)[:, None])
    return np.concatenate(points)


def segments_blocked(origin: np.ndarray, points: np.ndarray, blockers: np.ndarray) -> np.ndarray:
    """[M, B] bool: the segment ``origin -> points[m]`` passes through the interior of
    ``blockers[b]`` ([B, 4, 2] counter-clockwise). Liang-Barsky on each box's half-planes."""
    if len(blockers) == 0:
        return np.zeros((len(points), 0), dtype=bool)
    edge = np.roll(blockers, -1, axis=1) - blockers  # [B, 4, 2]
    inward = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)  # left of a counter-clockwise edge
    inward /= np.linalg.norm(inward, axis=-1, keepdims=True)
    # inside: inward . (origin + t * (point - origin) - corner) > _INTERIOR, t in (0, 1]
    base = np.einsum("bkd,bkd->bk", inward, origin - blockers) - _INTERIOR  # [B, 4]
    rate = np.einsum("bkd,md->mbk", inward, points - origin)  # [M, B, 4]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -base / rate  # t where the segment crosses the half-plane's line
    low = np.where(rate > 0, bound, -np.inf).max(axis=2)
    high = np.where(rate < 0, bound, np.inf).min(axis=2)
    never = ((rate == 0) & (base <= 0)).any(axis=2)  # parallel and outside
    return ~never & (np.minimum(high, 1.0) > np.maximum(low, 0.0))


def oracle_labels(
    states: np.ndarray, valid: np.ndarray, agent_type: np.ndarray, ego_index: int, config: OcclusionConfig = OcclusionConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """(labels [N, T] int8, metres of outline in clear view [N, T]) by the rules of
    ``rmp.occlusion``, computed by sampling (world frame throughout)."""
    states = np.asarray(states, dtype=np.float64)
    n, t = valid.shape
    length, width = box_sizes(states, agent_type)  # the data's size rule (defaults for missing sizes)
    labels = np.full((n, t), UNKNOWN, dtype=np.int8)
    clear = np.zeros((n, t))  # metres of outline, in the field of view, reached from the ego's centre
    for step in np.flatnonzero(valid[ego_index]):
        ego_centre = states[ego_index, step, [X, Y]]
        heading = states[ego_index, step, HEADING]
        forward = np.array([np.cos(heading), np.sin(heading)])
        view = rectangle(ego_centre + forward * (config.ahead - config.behind) / 2, heading, config.ahead + config.behind, 2 * config.side)
        ego_box = rectangle(ego_centre, heading, length[ego_index, step], width[ego_index, step])
        agents = [a for a in np.flatnonzero(valid[:, step]) if a != ego_index]
        polygons = {a: rectangle(states[a, step, [X, Y]], states[a, step, HEADING], length[a, step], width[a, step]) for a in agents}
        in_view = {a: area(clip(polygons[a], view)) > _AREA for a in agents}
        contact = {a: in_view[a] and area(clip(polygons[a], ego_box)) > _AREA for a in agents}
        blockers = [a for a in agents if not contact[a]]  # out-of-view boxes included: they may block too
        corners = np.array([polygons[a] for a in blockers]).reshape(-1, 4, 2)
        labels[ego_index, step] = VISIBLE
        for a in agents:
            if not in_view[a]:
                labels[a, step] = OUT_OF_VIEW
                continue
            if contact[a]:
                labels[a, step] = VISIBLE
                continue
            points = outline(polygons[a])
            relative = (points - ego_centre) @ np.stack([forward, [-forward[1], forward[0]]], axis=1)
            inside = (
                (relative[:, 0] >= -config.behind) & (relative[:, 0] <= config.ahead) & (np.abs(relative[:, 1]) <= config.side)
            )
            points = points[inside]
            # the target's own box is among the blockers: it hides its far side, never its near side
            hidden = segments_blocked(ego_centre, points, corners).any(axis=1)
            clear[a, step] = (~hidden).sum() * SPACING
            labels[a, step] = VISIBLE if (~hidden).any() else OCCLUDED
    return labels, clear


# ----------------------------------------------------------------------------- scenes


VEHICLE, PEDESTRIAN, CYCLIST = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)


def world_scene(boxes: list[tuple[float, float, float, float, float]], ego_heading: float = 0.7, shift=(310.0, -42.0)):
    """Static boxes given in the ego's frame (x, y, heading, length, width; agent 0 the ego),
    placed in a world frame rotated by ``ego_heading`` and shifted: (states, valid, types)."""
    states = np.zeros((len(boxes), 1, NUM_FEATURES))
    rotation = np.array([[np.cos(ego_heading), -np.sin(ego_heading)], [np.sin(ego_heading), np.cos(ego_heading)]])
    for k, (x, y, heading, length, width) in enumerate(boxes):
        states[k, 0, [X, Y]] = rotation @ [x, y] + np.asarray(shift)
        states[k, 0, [HEADING, LENGTH, WIDTH]] = heading + ego_heading, length, width
    return states, np.ones((len(boxes), 1), dtype=bool), np.full(len(boxes), VEHICLE, np.int8)


def random_scene(seed: int, agents: int = 25, steps: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cars, trucks, cyclists, pedestrians, thin boxes, boxes touching or overlapping the ego and
    each other, around an ego (agent 0) far from the world origin."""
    rng = np.random.default_rng(seed)
    kinds = rng.choice(5, agents, p=[0.45, 0.1, 0.15, 0.2, 0.1])
    size_table = np.array([[4.6, 1.9], [12.0, 2.5], [1.8, 0.6], [0.5, 0.5], [3.0, 0.1]])
    sizes = size_table[kinds] * rng.uniform(0.8, 1.25, (agents, 1))
    sizes[0] = [4.6, 1.9]
    start = np.column_stack([rng.uniform(-20, 60, agents), rng.uniform(-42, 42, agents)])
    near = rng.random(agents) < 0.08  # some close enough to overlap the ego
    start[near] = rng.uniform(-3, 3, (int(near.sum()), 2))
    start[0] = 0.0
    drift = rng.uniform(-1.5, 1.5, (agents, steps, 2)).cumsum(axis=1)
    drift[0] = 0.0
    ego_heading = rng.uniform(-np.pi, np.pi)
    rotation = np.array([[np.cos(ego_heading), -np.sin(ego_heading)], [np.sin(ego_heading), np.cos(ego_heading)]])
    states = np.zeros((agents, steps, NUM_FEATURES))
    states[..., [X, Y]] = (start[:, None] + drift) @ rotation.T + np.array([-1234.5, 678.9])
    states[..., HEADING] = rng.uniform(-np.pi, np.pi, (agents, steps))
    states[0, :, HEADING] = ego_heading
    states[..., LENGTH] = sizes[:, None, 0]
    states[..., WIDTH] = sizes[:, None, 1]
    types = np.array([VEHICLE, VEHICLE, CYCLIST, PEDESTRIAN, int(AgentType.OTHER)], np.int8)[kinds]
    valid = rng.random((agents, steps)) > 0.1
    valid[0] = True
    return states, valid, types


# ----------------------------------------------------------------------------- tests


def test_oracle_on_hand_built_cases() -> None:
    states, valid, types = world_scene(
        [
            (0.0, 0.0, 0.0, 4.5, 1.8),  # ego
            (10.0, 0.0, 0.0, 4.0, 4.0),  # wall ahead
            (20.0, 0.0, 0.0, 1.0, 1.0),  # wholly in its shadow
            (20.0, 10.0, 0.0, 2.0, 2.0),  # clear
            (70.0, 0.0, 0.0, 4.5, 1.8),  # beyond the field of view
        ]
    )
    labels, clear = oracle_labels(states, valid, types, 0)
    assert labels[:, 0].tolist() == [VISIBLE, VISIBLE, OCCLUDED, VISIBLE, OUT_OF_VIEW]
    assert clear[1, 0] == pytest.approx(4.0, abs=3 * SPACING)  # only the near face of the wall
    assert clear[3, 0] == pytest.approx(4.0, abs=4 * SPACING)  # the face towards the ego and the one towards its side
    assert clear[2, 0] == 0.0


def test_geometry_agrees_with_the_oracle_on_random_scenes() -> None:
    config = OcclusionConfig()
    total = agree = 0
    for seed in range(40):
        states, valid, types = random_scene(seed)
        labels = label_visibility(states, valid, types, 0, config)
        expected, clear = oracle_labels(states, valid, types, 0, config)
        others = valid.copy()
        others[0] = False
        total += int(others.sum())
        agree += int((labels == expected)[others].sum())
        np.testing.assert_array_equal(labels == OUT_OF_VIEW, expected == OUT_OF_VIEW)  # the same field of view
        wrongly_hidden = (labels == OCCLUDED) & (clear >= 0.5)
        assert not wrongly_hidden.any(), f"seed {seed}: agents {np.argwhere(wrongly_hidden).tolist()} have >= 0.5 m in clear view"
    assert total > 3000 and agree / total >= 0.99, f"{agree} / {total}"


def test_box_overlapping_the_observer_does_not_block() -> None:
    scene = [
        (0.0, 0.0, 0.0, 4.5, 1.8),  # ego
        (0.5, 0.3, 0.2, 4.6, 1.9),  # a car merged with the ego: contains its centre
        (2.0, -2.4, 0.0, 4.5, 3.5),  # overlaps the ego's box, not its centre, over its right-front quadrant
        (20.0, 0.5, 0.0, 4.5, 1.8),
        (15.0, -15.0, 0.3, 4.5, 1.8),
        (-7.0, 3.0, 0.0, 1.0, 1.0),
    ]
    for method in ("geometry", "grid"):
        states, valid, types = world_scene(scene)
        labels = label_visibility(states, valid, types, 0, OcclusionConfig(method=method))
        assert (labels[:, 0] == VISIBLE).all(), method
    expected, _ = oracle_labels(states, valid, types, 0)
    assert (expected[:, 0] == VISIBLE).all()
    # the same box moved off the ego blocks again
    moved = [box if k != 2 else (5.0, -3.9, 0.0, 4.5, 3.5) for k, box in enumerate(scene)]
    states, valid, types = world_scene(moved + [(30.0, -23.4, 0.0, 1.0, 1.0)])
    labels = label_visibility(states, valid, types, 0)
    assert labels[-1, 0] == OCCLUDED and oracle_labels(states, valid, types, 0)[0][-1, 0] == OCCLUDED


@pytest.mark.parametrize(
    "scene",
    [
        # touching edge to edge: the contact line hides nothing, the box behind the pair is hidden
        [(0.0, 0.0, 0.0, 4.5, 1.8), (10.0, 0.0, 0.0, 2.0, 4.0), (12.0, 0.0, 0.0, 2.0, 4.0), (30.0, 0.0, 0.0, 1.0, 1.0)],
        # two identical boxes: both are seen
        [(0.0, 0.0, 0.0, 4.5, 1.8), (10.0, 3.0, 0.4, 4.5, 1.8), (10.0, 3.0, 0.4, 4.5, 1.8)],
        # overlapping boxes: a small one sticking out of a big one's near side, another inside it
        [(0.0, 0.0, 0.0, 4.5, 1.8), (15.0, 0.0, 0.2, 6.0, 6.0), (12.2, 0.5, 0.9, 1.5, 0.8), (15.0, 0.0, 0.0, 1.0, 1.0)],
        # a target across the field of view's front edge, hidden inside it and clear beyond it
        [(0.0, 0.0, 0.0, 4.5, 1.8), (40.0, 0.0, 0.0, 2.0, 6.0), (50.0, 0.0, 0.0, 6.0, 2.0)],
        # ... and clear inside it, hidden beyond: visible
        [(0.0, 0.0, 0.0, 4.5, 1.8), (40.0, 12.0, 0.0, 2.0, 6.0), (50.0, 0.0, 0.0, 6.0, 2.0)],
        # a pedestrian ahead and cars far behind it, slightly off its shadow's axis
        [(0.0, 0.0, 0.0, 4.5, 1.8), (2.5, 0.0, 0.0, 0.5, 0.5), (30.0, 3.3, 0.0, 4.5, 1.8), (30.0, -3.5, 0.0, 4.5, 1.8)],
        # a truck beside the ego and a pedestrian just past its end
        [(0.0, 0.0, 0.0, 4.5, 1.8), (6.0, 3.5, 0.0, 12.0, 2.5), (13.0, 6.0, 0.0, 0.5, 0.5), (14.0, 9.0, 0.0, 0.5, 0.5)],
        # boxes behind the ego, a blocker across the -pi / pi seam
        [(0.0, 0.0, 0.0, 4.5, 1.8), (-6.0, 0.0, np.pi / 2, 4.5, 1.8), (-9.5, 0.1, 0.0, 1.0, 1.0), (-9.5, 3.0, 0.0, 1.0, 1.0)],
    ],
)
def test_hand_built_scenes_match_the_oracle(scene: list[tuple[float, float, float, float, float]]) -> None:
    states, valid, types = world_scene(scene)
    labels = label_visibility(states, valid, types, 0)
    expected, clear = oracle_labels(states, valid, types, 0)
    assert labels[:, 0].tolist() == expected[:, 0].tolist(), clear[:, 0]


def test_thin_box_behind_a_pedestrian_is_seen_past_it() -> None:
    # the grid's scene (test_occlusion.py): the thin box's shadow covers the far box's lower part;
    # its whole near face (0.98 m) and 0.34 m of its lower face stay in clear view
    scene = [(0.0, 0.0, 0.0, 4.5, 1.8), (10.5, 3.05, 0.0, 3.0, 0.1), (20.5, 7.5, 0.0, 0.98, 0.98)]
    states, valid, types = world_scene(scene)
    expected, clear = oracle_labels(states, valid, types, 0)
    assert clear[2, 0] == pytest.approx(0.98 + 0.34, abs=3 * SPACING)
    assert label_visibility(states, valid, types, 0)[:, 0].tolist() == [VISIBLE, VISIBLE, VISIBLE] == expected[:, 0].tolist()
