"""Helpers the readers share: long-table rows -> grid, map polyline index, checks that name the file."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rmp.data.readers import ReaderError
from rmp.scenario import NUM_FEATURES, PolylineType

# Polylines longer than this are cut into pieces sharing their end points, so one long road edge
# does not pad every polyline of the map (the cache resamples and cuts them again anyway).
MAX_POINTS_PER_POLYLINE = 128


def csv_line(row: int) -> int:
    """1-based line number in a CSV file with one header line of the data row ``row`` (0-based)."""
    return int(row) + 2


def require_finite(values: np.ndarray, path: str | os.PathLike, what: str, rows: np.ndarray | None = None) -> None:
    """Raise ``ReaderError`` naming the first row (CSV line) where ``values`` [R, ...] is NaN or infinite."""
    values = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        where = f"line {csv_line(rows[first] if rows is not None else first)}"
        raise ReaderError(f"{path}: {where}: {what} is NaN, empty or infinite ({int(bad.sum())} rows like it)")


def scatter_grid(
    agent: np.ndarray,
    step: np.ndarray,
    num_agents: int,
    num_steps: int,
    columns: dict[int, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Place long-table rows on the [N, T, F] grid.

    ``agent``, ``step``: [R] integer cell of each row; ``columns``: feature index -> [R] values.
    Features not given stay 0. Where two rows hit one cell the later row wins. Returns
    ``states`` [N, T, F] float64 and ``valid`` [N, T] bool.
    """
    states = np.zeros((num_agents, num_steps, NUM_FEATURES), dtype=np.float64)
    valid = np.zeros((num_agents, num_steps), dtype=bool)
    for feature, values in columns.items():
        states[agent, step, feature] = values
    valid[agent, step] = True
    return states, valid


def resample_count(points: np.ndarray, count: int) -> np.ndarray:
    """Resample a [P, D] polyline to ``count`` points evenly spaced along its (D-dimensional) arc length.

    Repeated points are dropped first; a polyline of zero length becomes ``count`` copies of its point.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("cannot resample an empty polyline")
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points, seg = points[keep], seg[seg > 1e-9]
    if len(points) == 1:
        return np.repeat(points, count, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(target, arc, points[:, d]) for d in range(points.shape[1])], axis=1)


def closed(points: np.ndarray) -> np.ndarray:
    """A polygon's [P, 2] exterior as a closed polyline (first point repeated at the end)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) > 2 and not np.allclose(points[0], points[-1]):
        points = np.concatenate([points, points[:1]])
    return points


class PolylineIndex:
    """All polylines of one map, padded once, with bounding boxes for fast queries around a point.

    Built once per map (and kept per process by the readers). ``points`` [L, P, 2] float32 metres,
    ``valid`` [L, P], ``types`` [L] int8 ``PolylineType``, ``boxes`` [L, 4] (xmin, ymin, xmax, ymax),
    ``owner`` [L] the index of the source polyline each piece comes from.
    """

    def __init__(self, polylines: Sequence[np.ndarray], types: Sequence[int], max_points: int = MAX_POINTS_PER_POLYLINE):
        pieces: list[np.ndarray] = []
        piece_types: list[int] = []
        owner: list[int] = []
        step = max_points - 1
        for index, (line, kind) in enumerate(zip(polylines, types)):
            line = np.asarray(line, dtype=np.float64)
            if line.ndim != 2 or len(line) == 0:
                continue
            line = line[:, :2]
            starts = range(0, max(len(line) - 1, 1), step) if len(line) > max_points else [0]
            for start in starts:
                pieces.append(line[start : start + max_points])
                piece_types.append(int(kind))
                owner.append(index)
        width = max((len(p) for p in pieces), default=1)
        self.points = np.zeros((len(pieces), width, 2), dtype=np.float32)
        self.valid = np.zeros((len(pieces), width), dtype=bool)
        self.boxes = np.zeros((len(pieces), 4), dtype=np.float64)
        for i, piece in enumerate(pieces):
            self.points[i, : len(piece)] = piece
            self.valid[i, : len(piece)] = True
            self.boxes[i] = (piece[:, 0].min(), piece[:, 1].min(), piece[:, 0].max(), piece[:, 1].max())
        self.types = np.asarray(piece_types, dtype=np.int8)
        self.owner = np.asarray(owner, dtype=np.int64)
        self.lengths = self.valid.sum(axis=1)

    def __len__(self) -> int:
        return len(self.types)

    def select(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map arrays (``map_points`` [S, P, 2], ``map_valid`` [S, P], ``map_type`` [S]) of ``rows``."""
        rows = np.asarray(rows, dtype=np.int64)
        width = int(self.lengths[rows].max()) if len(rows) else 1
        return self.points[rows, :width].copy(), self.valid[rows, :width].copy(), self.types[rows].copy()

    def near(self, x: float, y: float, radius: float | None) -> np.ndarray:
        """Rows whose bounding box meets the square of half-side ``radius`` metres around (x, y); all if None."""
        if radius is None:
            return np.arange(len(self))
        b = self.boxes
        hit = (b[:, 0] <= x + radius) & (b[:, 2] >= x - radius) & (b[:, 1] <= y + radius) & (b[:, 3] >= y - radius)
        return np.flatnonzero(hit)

    def query(self, x: float, y: float, radius: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.select(self.near(x, y, radius))


def empty_map() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 1, 2), np.float32), np.zeros((0, 1), bool), np.zeros(0, np.int8)


def anchor_point(xy: np.ndarray, valid: np.ndarray, index: int, current_step: int) -> tuple[float, float]:
    """Position of agent ``index`` at its last valid step up to ``current_step`` (else its first valid)."""
    steps = np.flatnonzero(valid[index, : current_step + 1])
    if len(steps) == 0:
        steps = np.flatnonzero(valid[index])
        step = int(steps[0])
    else:
        step = int(steps[-1])
    return float(xy[index, step, 0]), float(xy[index, step, 1])


def take_limit(items: list[Any], limit: int | None) -> list[Any]:
    if limit is not None and limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit}")
    return items if limit is None else items[:limit]


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise ReaderError(f"{path}: {what} not found")
    return path


LANE = int(PolylineType.LANE_CENTERLINE)
BOUNDARY = int(PolylineType.LANE_BOUNDARY)
EDGE = int(PolylineType.ROAD_EDGE)
CROSSWALK = int(PolylineType.CROSSWALK)
