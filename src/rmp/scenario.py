"""The scenario grid: the data model of the whole project.

A scenario is a grid of agents x timesteps. Each cell holds one agent's state at one step
(``FEATURES``: x, y in metres, heading in radians counter-clockwise from +x, vx, vy in m/s,
length, width in metres) and a validity flag. Around it: the agent types, track ids, the ego
(whose point of view is used; the AV in Argoverse), the focal and scored agents, the horizons
and the road map as polylines.

Frames. Readers produce scenarios in the *source* frame (the dataset's own coordinates).
``normalize`` moves a scenario into the *scene* frame (origin at the anchor agent's last
observed position, its heading along +x) and records the transform in ``Scenario.frame``, so
``to_source_frame`` can send predictions back. This module is the one place that does it.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np

FEATURES: tuple[str, ...] = ("x", "y", "heading", "vx", "vy", "length", "width")
X, Y, HEADING, VX, VY, LENGTH, WIDTH = range(len(FEATURES))
NUM_FEATURES = len(FEATURES)


class AgentType(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3


class PolylineType(enum.IntEnum):
    LANE_CENTERLINE = 0
    LANE_BOUNDARY = 1
    ROAD_EDGE = 2
    CROSSWALK = 3


class Visibility(enum.IntEnum):
    """Per-cell visibility labels from the ego's point of view (see ``rmp.occlusion``)."""

    UNKNOWN = -1  # no label (invalid cell, or the scenario was never labelled)
    OCCLUDED = 0
    VISIBLE = 1
    OUT_OF_VIEW = 2


# Typical sizes (length, width in metres) for sources that give none.
DEFAULT_SIZE: dict[AgentType, tuple[float, float]] = {
    AgentType.VEHICLE: (4.5, 1.8),
    AgentType.PEDESTRIAN: (0.5, 0.5),
    AgentType.CYCLIST: (1.8, 0.6),
    AgentType.OTHER: (1.0, 1.0),
}


class ScenarioError(ValueError):
    """A scenario that breaks the grid's contract (shapes, NaNs, no valid agent...)."""


@dataclasses.dataclass
class SceneFrame:
    """A rigid transform: scene = R(-theta) @ (source - origin).

    ``origin`` is in source-frame metres, ``theta`` the scene's +x axis in source-frame radians.
    """

    origin_x: float = 0.0
    origin_y: float = 0.0
    theta: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.origin_x, self.origin_y, self.theta], dtype=np.float64)

    @classmethod
    def from_array(cls, values: np.ndarray) -> "SceneFrame":
        return cls(float(values[0]), float(values[1]), float(values[2]))

    def compose(self, inner: "SceneFrame") -> "SceneFrame":
        """The frame of ``inner`` (given in this frame's coordinates) expressed in source terms."""
        c, s = np.cos(self.theta), np.sin(self.theta)
        ox = self.origin_x + c * inner.origin_x - s * inner.origin_y
        oy = self.origin_y + s * inner.origin_x + c * inner.origin_y
        return SceneFrame(float(ox), float(oy), float(wrap_angle(self.theta + inner.theta)))


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def transform_points(points: np.ndarray, frame: SceneFrame, inverse: bool = False) -> np.ndarray:
    """Map ``[..., 2]`` points source -> scene (``inverse=False``) or scene -> source."""
    points = np.asarray(points, dtype=np.float64)
    origin = np.array([frame.origin_x, frame.origin_y])
    if inverse:
        return points @ _rotation(frame.theta).T + origin
    return (points - origin) @ _rotation(frame.theta)


def transform_vectors(vectors: np.ndarray, frame: SceneFrame, inverse: bool = False) -> np.ndarray:
    """Rotate ``[..., 2]`` free vectors (velocities) between frames."""
    vectors = np.asarray(vectors, dtype=np.float64)
    if inverse:
        return vectors @ _rotation(frame.theta).T
    return vectors @ _rotation(frame.theta)


@dataclasses.dataclass
class Scenario:
    """One traffic scenario on an agents x timesteps grid.

    Shapes: N agents, T = history_steps + future_steps steps, F = len(FEATURES),
    S polylines of at most P points.
    """

    scenario_id: str
    source: str
    states: np.ndarray  # [N, T, F] float32, FEATURES order
    valid: np.ndarray  # [N, T] bool
    agent_type: np.ndarray  # [N] int8, AgentType
    track_ids: np.ndarray  # [N] str
    ego_index: int
    focal_index: int  # the agent to predict in single-agent benchmarks (= ego when none)
    scored: np.ndarray  # [N] bool, agents the benchmark scores
    history_steps: int
    future_steps: int
    time_step: float  # seconds
    map_points: np.ndarray  # [S, P, 2] float32
    map_valid: np.ndarray  # [S, P] bool
    map_type: np.ndarray  # [S] int8, PolylineType
    visibility: np.ndarray | None = None  # [N, T] int8, Visibility
    frame: SceneFrame = dataclasses.field(default_factory=SceneFrame)
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return int(self.states.shape[0])

    @property
    def num_steps(self) -> int:
        return self.history_steps + self.future_steps

    def validate(self) -> "Scenario":
        """Check shapes, dtypes and values; raise ``ScenarioError`` naming what is wrong."""
        where = f"scenario {self.scenario_id!r} ({self.source})"
        n, t = self.num_agents, self.num_steps
        if self.states.ndim != 3 or self.states.shape[1:] != (t, NUM_FEATURES):
            raise ScenarioError(f"{where}: states has shape {self.states.shape}, expected [N, {t}, {NUM_FEATURES}]")
        for name, array, shape in (
            ("valid", self.valid, (n, t)),
            ("agent_type", self.agent_type, (n,)),
            ("track_ids", self.track_ids, (n,)),
            ("scored", self.scored, (n,)),
        ):
            if array.shape != shape:
                raise ScenarioError(f"{where}: {name} has shape {array.shape}, expected {list(shape)}")
        if self.visibility is not None and self.visibility.shape != (n, t):
            raise ScenarioError(f"{where}: visibility has shape {self.visibility.shape}, expected [{n}, {t}]")
        if n == 0 or not self.valid.any():
            raise ScenarioError(f"{where}: no valid agent")
        if not 0 <= self.ego_index < n or not 0 <= self.focal_index < n:
            raise ScenarioError(f"{where}: ego_index {self.ego_index} / focal_index {self.focal_index} out of range for {n} agents")
        if not np.isfinite(self.states[self.valid]).all():
            raise ScenarioError(f"{where}: NaN or infinite state in a valid cell")
        if self.map_points.ndim != 3 or self.map_points.shape[-1] != 2:
            raise ScenarioError(f"{where}: map_points has shape {self.map_points.shape}, expected [S, P, 2]")
        if self.map_valid.shape != self.map_points.shape[:2] or self.map_type.shape != self.map_points.shape[:1]:
            raise ScenarioError(f"{where}: map_valid / map_type do not match map_points {self.map_points.shape}")
        if not np.isfinite(self.map_points[self.map_valid]).all():
            raise ScenarioError(f"{where}: NaN or infinite map point")
        if self.time_step <= 0:
            raise ScenarioError(f"{where}: time_step must be positive, got {self.time_step}")
        return self

    def anchor_index(self, anchor: str = "focal") -> int:
        if anchor == "focal":
            return self.focal_index
        if anchor == "ego":
            return self.ego_index
        raise ValueError(f"anchor must be 'focal' or 'ego', got {anchor!r}")


def last_observed(valid: np.ndarray, history_steps: int) -> np.ndarray:
    """Index of each agent's last valid history step, -1 where it has none. ``valid``: [N, T]."""
    hist = valid[:, :history_steps]
    steps = np.arange(history_steps)
    return np.where(hist.any(axis=1), np.max(np.where(hist, steps, -1), axis=1), -1)


def anchor_frame(scenario: Scenario, anchor: str = "focal") -> SceneFrame:
    """Scene frame at the anchor agent's last observed state (in the scenario's current frame)."""
    index = scenario.anchor_index(anchor)
    step = int(last_observed(scenario.valid[index : index + 1], scenario.history_steps)[0])
    if step < 0:
        raise ScenarioError(
            f"scenario {scenario.scenario_id!r}: the {anchor} agent (index {index}) has no valid history step"
        )
    state = scenario.states[index, step]
    return SceneFrame(float(state[X]), float(state[Y]), float(state[HEADING]))


def _move(scenario: Scenario, frame: SceneFrame, inverse: bool) -> Scenario:
    states = scenario.states.astype(np.float64, copy=True)
    states[..., [X, Y]] = transform_points(states[..., [X, Y]], frame, inverse)
    states[..., [VX, VY]] = transform_vectors(states[..., [VX, VY]], frame, inverse)
    delta = frame.theta if inverse else -frame.theta
    states[..., HEADING] = wrap_angle(states[..., HEADING] + delta)
    states[~scenario.valid] = 0.0
    map_points = np.zeros(scenario.map_points.shape)  # padding stays 0; rows are mostly padding
    map_points[scenario.map_valid] = transform_points(scenario.map_points[scenario.map_valid], frame, inverse)
    return dataclasses.replace(
        scenario, states=states.astype(np.float32), map_points=map_points.astype(np.float32)
    )


def normalize(scenario: Scenario, anchor: str = "focal") -> Scenario:
    """Move a scenario into the scene frame of its anchor (``"focal"`` or ``"ego"``).

    The returned scenario's ``frame`` is the transform from the original source frame, so
    ``denormalize`` (or ``to_source_frame`` for predictions) undoes it exactly.
    """
    local = anchor_frame(scenario, anchor)
    moved = _move(scenario, local, inverse=False)
    moved.frame = scenario.frame.compose(local)
    return moved


def denormalize(scenario: Scenario) -> Scenario:
    """Send a normalised scenario back to its source frame."""
    moved = _move(scenario, scenario.frame, inverse=True)
    moved.frame = SceneFrame()
    return moved


def to_source_frame(points: np.ndarray, frame: SceneFrame | np.ndarray) -> np.ndarray:
    """Scene-frame ``[..., 2]`` positions (e.g. predictions) -> source-frame positions."""
    if not isinstance(frame, SceneFrame):
        frame = SceneFrame.from_array(np.asarray(frame))
    return transform_points(points, frame, inverse=True)


def heading_from_positions(
    xy: np.ndarray, valid: np.ndarray, min_distance: float = 0.2, unknown: float = 0.0
) -> np.ndarray:
    """Heading per cell from past positions only, for sources without one.

    ``xy``: [N, T, 2] metres, ``valid``: [N, T]. The heading of cell t is the direction from the
    agent's latest earlier valid cell that lies at least ``min_distance`` metres away, to cell t
    (a backward difference over as many steps as the agent needs to move that far, so slow agents
    get a heading too). Where no earlier cell is that far, the last such heading is carried
    *forward*; before an agent's first one the heading is unknown and set to ``unknown`` (0 rad:
    nothing from the past tells more, and nothing from the future may be used). Returns [N, T] radians.
    """
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    n, t = valid.shape
    heading = np.full((n, t), float(unknown))
    if n == 0 or t == 0:
        return heading
    steps = np.arange(t)
    x, y = xy[..., 0], xy[..., 1]
    # [N, T (cell), T (earlier cell)]: is the earlier cell far enough, valid and really earlier?
    far = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2 >= min_distance * min_distance
    far &= (steps[None, :] < steps[:, None])[None] & valid[:, None, :]
    latest = np.where(far, steps[None, None, :], -1).max(axis=2)  # [N, T], -1 where none
    reliable = (latest >= 0) & valid
    source = np.take_along_axis(xy[..., :2], np.maximum(latest, 0)[..., None], axis=1)  # [N, T, 2]
    raw = np.arctan2(y - source[..., 1], x - source[..., 0])
    # carry the last reliable heading forward, never backward
    last = np.maximum.accumulate(np.where(reliable, steps[None], -1), axis=1)
    carried = np.take_along_axis(raw, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, carried, heading)


def velocity_from_positions(
    xy: np.ndarray, valid: np.ndarray, time_step: float, max_gap: int = 1
) -> np.ndarray:
    """Velocity [N, T, 2] (m/s) by *backward* differences of positions only.

    ``xy``: [N, T, 2] metres, ``valid``: [N, T], ``time_step`` seconds. Cell t takes
    ``(xy_t - xy_s) / ((t - s) * time_step)`` with s its agent's previous valid cell, if at most
    ``max_gap`` steps back. A track's first cell (or a cell after a longer gap) has no past to
    difference against: its velocity is unknown and set to 0, never a forward difference (that
    would put the next, possibly future, position into the cell).
    """
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    vel = np.zeros(xy.shape[:2] + (2,), dtype=np.float64)
    done = ~valid
    for gap in range(1, max(int(max_gap), 1) + 1):
        if gap >= valid.shape[1] or done.all():
            break
        # cells whose previous valid cell is exactly ``gap`` steps back (nearer ones are done already)
        hit = ~done[:, gap:] & valid[:, :-gap]
        diff = (xy[:, gap:, :2] - xy[:, :-gap, :2]) / (gap * time_step)
        vel[:, gap:] = np.where(hit[..., None], diff, vel[:, gap:])
        done = done.copy()
        done[:, gap:] |= hit
    return vel


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a [P, 2] polyline at (about) equal arc-length spacing, keeping both ends."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return points.copy()
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    if total <= 0:
        return points[:1].copy()
    count = max(int(np.ceil(total / spacing)) + 1, 2)
    target = np.linspace(0.0, total, count)
    return np.stack([np.interp(target, arc, points[:, 0]), np.interp(target, arc, points[:, 1])], axis=1)


def _resample_lines(flat: np.ndarray, sizes: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample many polylines (concatenated ``flat`` [sum P_i, 2], ``sizes`` [L]) at ``spacing``.

    Vectorised over all lines; each keeps both ends. Returns the new flat points and sizes.
    """
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    seg = np.zeros(len(flat))
    seg[1:] = np.linalg.norm(np.diff(flat, axis=0), axis=1)
    seg[starts] = 0.0  # no segment joins two lines
    arc = np.cumsum(seg)
    arc -= np.repeat(arc[starts], sizes)
    total = arc[starts + sizes - 1]
    counts = np.where(total > 0, np.maximum(np.ceil(total / spacing).astype(np.int64) + 1, 2), 1)
    offset = np.concatenate([[0.0], np.cumsum(total + 1.0)[:-1]])  # keeps the global key increasing
    key = arc + np.repeat(offset, sizes)
    line = np.repeat(np.arange(len(sizes)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    fraction = within / np.maximum(counts[line] - 1, 1)
    target = offset[line] + total[line] * fraction
    first, last = starts[line], starts[line] + sizes[line] - 1
    low = np.clip(np.searchsorted(key, target, side="right") - 1, first, np.maximum(last - 1, first))
    high = np.minimum(low + 1, last)
    span = key[high] - key[low]
    weight = np.clip(np.where(span > 0, (target - key[low]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
    points = flat[low] + weight[:, None] * (flat[high] - flat[low])
    return points, counts


def pack_polylines(
    polylines: list[np.ndarray],
    types: list[int],
    points_per_polyline: int,
    spacing: float | None = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn variable-length polylines into the fixed [S, P, 2] map arrays.

    Each polyline is resampled at ``spacing`` metres (``None`` keeps the source's points) and cut
    into pieces of at most ``points_per_polyline`` points that share their end points, so no
    segment of the road is lost; points that are not finite are dropped, and polylines left empty.
    Returns ``map_points`` [S, P, 2], ``map_valid`` [S, P], ``map_type`` [S].
    """
    lines = [np.asarray(line, dtype=np.float64)[:, :2] for line in polylines]
    flat = np.concatenate(lines) if lines else np.zeros((0, 2))
    sizes = np.array([len(line) for line in lines], dtype=np.int64)
    return pack_flat_polylines(flat, sizes, np.asarray([int(k) for k in types], dtype=np.int8), points_per_polyline,
                               spacing)


def pack_flat_polylines(
    flat: np.ndarray,
    sizes: np.ndarray,
    types: np.ndarray,
    points_per_polyline: int,
    spacing: float | None = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pack_polylines`` of L polylines stored back to back: ``flat`` [sum P_i, >= 2] metres, ``sizes`` [L]
    points per polyline, ``types`` [L] ``PolylineType``. Vectorised over all polylines."""
    p = points_per_polyline
    flat = np.asarray(flat, dtype=np.float64)[:, :2]
    sizes = np.asarray(sizes, dtype=np.int64)
    finite = np.isfinite(flat).all(axis=1)
    if not finite.all():
        line = np.repeat(np.arange(len(sizes)), sizes)
        flat, sizes = flat[finite], np.bincount(line[finite], minlength=len(sizes))
    kept = sizes > 0
    kinds = np.asarray(types, dtype=np.int8)[: len(sizes)][kept]
    sizes = sizes[kept]
    if not len(sizes):
        return np.zeros((0, p, 2), np.float32), np.zeros((0, p), bool), np.zeros(0, np.int8)
    if spacing is not None:
        flat, sizes = _resample_lines(flat, sizes, spacing)
    starts = np.cumsum(sizes) - sizes
    pieces = np.where(sizes <= p, 1, -(-(sizes - 1) // (p - 1)))  # ceil((n - 1) / (p - 1))
    owner = np.repeat(np.arange(len(sizes)), pieces)
    rank = np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    first = starts[owner] + rank * (p - 1)
    index = first[:, None] + np.arange(p)[None]  # [S, P]
    map_valid = index < (starts + sizes)[owner][:, None]
    map_points = np.where(map_valid[..., None], flat[np.minimum(index, len(flat) - 1)], 0.0).astype(np.float32)
    return map_points, map_valid, kinds[owner]
