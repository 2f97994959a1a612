"""Argoverse 2 motion forecasting: ``<split>/<id>/scenario_<id>.parquet`` + ``log_map_archive_<id>.json``.

Grid: 110 steps at 10 Hz (0.1 s), 50 history + 60 future (``timestep`` is the step index); test
parquets hold the 50 observed steps only, so their future cells are invalid.

Agents: every ``track_id`` with the file's position, heading and velocity (all measured: AV2 ships
them per timestep, so nothing is derived); AV2 gives no size, so ``DEFAULT_SIZE`` of the agent type
is used. Types: vehicle, bus -> VEHICLE; pedestrian ->
PEDESTRIAN; cyclist, motorcyclist, riderless_bicycle -> CYCLIST; static, background,
construction, unknown -> OTHER. Ego: track "AV"; focal: ``focal_track_id``; scored:
``object_category`` 2 (scored) or 3 (focal).

Map (all of the scenario's local map, which AV2 already crops to the scene): lane centrelines as
the av2 API derives them (both boundaries resampled to 10 points evenly along their 3-D arc length,
then averaged), both lane boundaries (LANE_BOUNDARY; a boundary two neighbouring lanes share is kept once),
drivable-area outlines (ROAD_EDGE) and
pedestrian crossings as closed polygons ``edge1 + reversed(edge2)`` (CROSSWALK). A stored
``centerline`` is ignored so that every map is derived the same way.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rmp.data.readers import DatasetPlan, ReaderError
from rmp.data.readers.base import BOUNDARY, CROSSWALK, EDGE, LANE, PolylineIndex, closed, resample_count, resample_many, take_limit, unique_cells
from rmp.scenario import DEFAULT_SIZE, HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, Scenario

SOURCE = "argoverse2"
TIME_STEP = 0.1
HISTORY_STEPS = 50
FUTURE_STEPS = 60
CENTERLINE_POINTS = 10
AV_TRACK_ID = "AV"
COLUMNS = ("observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
           "heading", "velocity_x", "velocity_y", "focal_track_id", "scenario_id")
SPLITS = ("train", "val", "test")

AGENT_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
    "riderless_bicycle": AgentType.CYCLIST,
    "static": AgentType.OTHER,
    "background": AgentType.OTHER,
    "construction": AgentType.OTHER,
    "unknown": AgentType.OTHER,
}


# ----------------------------------------------------------------------------- map


def _points(records: Any, path: Path, what: str) -> np.ndarray:
    """[{x, y, z}, ...] -> [P, 3] float64 (z = 0 where absent)."""
    try:
        points = np.array([(p["x"], p["y"], p.get("z", 0.0)) for p in records], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as error:
        raise ReaderError(f"{path}: {what}: points must be a list of {{x, y, z}}: {error!r}") from error
    if points.ndim != 2 or len(points) == 0:
        raise ReaderError(f"{path}: {what}: no points")
    if not np.isfinite(points).all():
        raise ReaderError(f"{path}: {what}: NaN coordinate")
    return points


def centerline(left: np.ndarray, right: np.ndarray, count: int = CENTERLINE_POINTS) -> np.ndarray:
    """The av2 API's lane centreline: both [P, D] boundaries resampled to ``count`` points along arc length, averaged."""
    return (resample_count(left, count) + resample_count(right, count)) / 2.0


def _flat_points(records: list[Any], path: Path, names: list[str]) -> list[np.ndarray]:
    """Many [{x, y, z}, ...] lists -> [P_i, 3] arrays, converted in one pass (z = 0 where absent)."""
    try:
        sizes = [len(r) for r in records]
        flat = np.array([(p["x"], p["y"], p.get("z", 0.0)) for r in records for p in r], dtype=np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError, AttributeError):
        return [_points(r, path, name) for r, name in zip(records, names)]  # slow path: names the bad record
    if min(sizes, default=1) == 0 or not np.isfinite(flat).all():
        return [_points(r, path, name) for r, name in zip(records, names)]
    ends = np.cumsum(sizes).tolist()
    return [flat[end - size : end] for end, size in zip(ends, sizes)]


def _unique_lines(lines: list[np.ndarray]) -> list[int]:
    """Indices of ``lines`` ([P_i, D]) keeping the first of each polyline that repeats, whichever way
    it runs (compared to the centimetre: end points, point count and coordinate sums)."""
    if not lines:
        return []
    sizes = np.array([len(line) for line in lines])
    flat = np.round(np.concatenate(lines)[:, :2], 2)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    first, last = flat[starts], flat[starts + sizes - 1]
    swap = (first[:, 0] > last[:, 0]) | ((first[:, 0] == last[:, 0]) & (first[:, 1] > last[:, 1]))
    low, high = np.where(swap[:, None], last, first), np.where(swap[:, None], first, last)
    sums = np.round(np.add.reduceat(flat, starts, axis=0), 1)
    keys = np.concatenate([low, high, sums, sizes[:, None]], axis=1) + 0.0  # + 0.0: -0.0 == 0.0
    _, first_rows = np.unique(keys, axis=0, return_index=True)
    return np.sort(first_rows).tolist()


def read_map(path: str | os.PathLike) -> tuple[list[np.ndarray], list[int]]:
    """Polylines ([P, 2] metres, city frame) and their ``PolylineType`` of one ``log_map_archive_*.json``.

    Neighbouring lanes share a boundary (one lane's left is the other's right, often in reverse
    order): each boundary is kept once.
    """
    path = Path(path)
    if not path.is_file():
        raise ReaderError(f"{path}: map file not found")
    try:
        payload = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ReaderError(f"{path}: not valid map JSON: {error}") from error
    if not isinstance(payload, dict) or not isinstance(payload.get("lane_segments"), dict):
        raise ReaderError(f"{path}: no 'lane_segments' (not an Argoverse 2 map archive)")
    records, names = [], []
    for key, lane in payload["lane_segments"].items():
        if not isinstance(lane, dict):
            raise ReaderError(f"{path}: lane_segments[{key}] is not an object")
        for side in ("left_lane_boundary", "right_lane_boundary"):
            records.append(lane.get(side))
            names.append(f"lane_segments[{key}].{side}")
    bounds = _flat_points(records, path, names)
    resampled = resample_many(bounds, CENTERLINE_POINTS)  # [2L, 10, 3]: left, right, left, right...
    centers = (resampled[0::2] + resampled[1::2]) / 2.0
    lines: list[np.ndarray] = [c[:, :2] for c in centers]
    types: list[int] = [LANE] * len(centers)
    lines += [bounds[k][:, :2] for k in _unique_lines(bounds)]
    types += [BOUNDARY] * (len(lines) - len(types))
    for key, area in (payload.get("drivable_areas") or {}).items():
        lines.append(closed(_points(area.get("area_boundary"), path, f"drivable_areas[{key}]")[:, :2]))
        types.append(EDGE)
    for key, crossing in (payload.get("pedestrian_crossings") or {}).items():
        edge1 = _points(crossing.get("edge1"), path, f"pedestrian_crossings[{key}].edge1")[:, :2]
        edge2 = _points(crossing.get("edge2"), path, f"pedestrian_crossings[{key}].edge2")[:, :2]
        lines.append(closed(np.concatenate([edge1, edge2[::-1]])))
        types.append(CROSSWALK)
    return lines, types


# ----------------------------------------------------------------------------- scenarios


def _read_parquet(path: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise ReaderError(f"{path}: scenario parquet not found")
    try:  # ParquetFile.read on one thread: twice as fast as read_table for these small files
        table = pq.ParquetFile(path).read(columns=list(COLUMNS), use_threads=False)
    except (pa.ArrowInvalid, OSError, KeyError) as error:
        raise ReaderError(f"{path}: not a readable Argoverse 2 scenario parquet: {str(error).splitlines()[0]}") from error
    missing = [name for name in COLUMNS if name not in table.column_names]
    if missing:
        raise ReaderError(f"{path}: not a readable Argoverse 2 scenario parquet: no column {', '.join(missing)}")
    return table


def read_scenario(
    path: str | os.PathLike,
    map_path: str | os.PathLike | None = None,
    *,
    test: bool | None = None,
    with_map: bool = True,
) -> Scenario:
    """Read one ``scenario_<id>.parquet`` (and its map JSON beside it) into a ``Scenario`` in the city frame.

    ``path`` may also be the scenario folder. ``test`` None infers it: no row after step 49.
    """
    path = Path(path)
    if path.is_dir():
        path = path / f"scenario_{path.name}.parquet"
    table = _read_parquet(path)
    if table.num_rows == 0:
        raise ReaderError(f"{path}: no rows")
    col = {name: table.column(name) for name in COLUMNS}
    for name in ("track_id", "object_type", "timestep", "object_category"):
        if col[name].null_count:
            row = int(np.flatnonzero(col[name].is_null().to_numpy(zero_copy_only=False))[0])
            raise ReaderError(f"{path}: row {row}: empty {name}")
    step = col["timestep"].to_numpy().astype(np.int64)
    total = HISTORY_STEPS + FUTURE_STEPS
    if step.min() < 0 or step.max() >= total:
        row = int(np.flatnonzero((step < 0) | (step >= total))[0])
        raise ReaderError(f"{path}: row {row}: timestep {step[row]} outside 0..{total - 1}")
    if test is None:
        test = bool(step.max() < HISTORY_STEPS)
    values = np.stack([col[name].to_numpy(zero_copy_only=False).astype(np.float64)
                       for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y")], axis=1)
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ReaderError(f"{path}: row {row}: NaN or missing position/heading/velocity ({int(bad.sum())} rows)")

    tracks = col["track_id"].combine_chunks().dictionary_encode()
    codes = tracks.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    track_ids = np.asarray(tracks.dictionary.to_pylist(), dtype=str)
    n = len(track_ids)
    states = np.zeros((n, total, 7), dtype=np.float64)
    valid = np.zeros((n, total), dtype=bool)
    keep = unique_cells(codes, step, values, str(path), track_ids, lambda row: f"row {row}")
    codes, step, values = codes[keep], step[keep], values[keep]
    for feature, k in ((X, 0), (Y, 1), (HEADING, 2), (VX, 3), (VY, 4)):
        states[codes, step, feature] = values[:, k]
    valid[codes, step] = True

    kinds = col["object_type"].combine_chunks().dictionary_encode()
    names = kinds.dictionary.to_pylist()
    unknown = [name for name in names if name not in AGENT_TYPES]
    if unknown:
        raise ReaderError(f"{path}: unknown object_type {unknown[0]!r}; expected one of {sorted(AGENT_TYPES)}")
    per_row = np.array([int(AGENT_TYPES[name]) for name in names], dtype=np.int8)[kinds.indices.to_numpy(zero_copy_only=False)]
    agent_type = np.full(n, int(AgentType.OTHER), dtype=np.int8)
    latest_first = np.argsort(step, kind="stable")[::-1]
    agent_type[codes[latest_first]] = per_row[latest_first]  # one type per track: its earliest row's, never a future row's
    category = np.zeros(n, dtype=np.int64)
    np.maximum.at(category, codes, col["object_category"].to_numpy().astype(np.int64))
    sizes = np.array([DEFAULT_SIZE[AgentType(t)] for t in range(len(AgentType))])
    states[..., LENGTH] = sizes[agent_type, 0][:, None]
    states[..., WIDTH] = sizes[agent_type, 1][:, None]
    states[~valid] = 0.0

    focal_ids = col["focal_track_id"].unique().to_pylist()
    if len(focal_ids) != 1 or focal_ids[0] is None:
        raise ReaderError(f"{path}: focal_track_id holds {focal_ids[:3]}, expected one track id")
    where = {tid: k for k, tid in enumerate(track_ids)}
    if focal_ids[0] not in where:
        raise ReaderError(f"{path}: no focal agent: focal_track_id {focal_ids[0]!r} has no rows")
    focal = where[focal_ids[0]]
    ego = where.get(AV_TRACK_ID, focal)
    scenario_ids = col["scenario_id"].unique().to_pylist()
    scenario_id = str(scenario_ids[0]) if scenario_ids and scenario_ids[0] else path.stem.removeprefix("scenario_")

    if with_map:
        map_file = Path(map_path) if map_path is not None else path.parent / f"log_map_archive_{scenario_id}.json"
        if not map_file.is_file() and map_path is None:
            found = sorted(path.parent.glob("log_map_archive_*.json"))
            map_file = found[0] if found else map_file
        lines, types = read_map(map_file)
        map_points, map_valid, map_type = PolylineIndex(lines, types).query(0.0, 0.0, None)
    else:
        map_points, map_valid, map_type = np.zeros((0, 1, 2), np.float32), np.zeros((0, 1), bool), np.zeros(0, np.int8)

    return Scenario(
        scenario_id=scenario_id,
        source=SOURCE,
        states=states.astype(np.float32),
        valid=valid,
        agent_type=agent_type,
        track_ids=track_ids,
        ego_index=ego,
        focal_index=focal,
        scored=category >= 2,
        history_steps=HISTORY_STEPS,
        future_steps=FUTURE_STEPS,
        time_step=TIME_STEP,
        map_points=map_points,
        map_valid=map_valid,
        map_type=map_type,
        metadata={"test": bool(test), "file": str(path), "object_category": category},
    )


# ----------------------------------------------------------------------------- batch


@dataclasses.dataclass(frozen=True)
class ScenarioItem:
    """One work unit: a scenario parquet (its map JSON lies beside it)."""

    path: str
    test: bool

    def __str__(self) -> str:
        return self.path


def convert_item(item: ScenarioItem) -> Iterator[Scenario]:
    """``write_cache`` convert function: one parquet -> one scenario."""
    yield read_scenario(item.path, test=item.test)


def plan(in_dir: Path, split: str, limit: int | None = None, **_: Any) -> DatasetPlan:
    """Work items of ``<in_dir>/<split>/<id>/scenario_<id>.parquet`` (or ``in_dir`` being the split folder)."""
    if split not in SPLITS:
        raise ReaderError(f"unknown Argoverse 2 split {split!r}; expected one of {list(SPLITS)}")
    in_dir = Path(in_dir)
    folder = in_dir / split if (in_dir / split).is_dir() else in_dir
    scenario_dirs = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    if not scenario_dirs:
        raise ReaderError(f"{folder}: no scenario folders")
    paths = [d / f"scenario_{d.name}.parquet" for d in scenario_dirs]
    items = [ScenarioItem(str(p), split == "test") for p in take_limit(paths, limit)]
    return DatasetPlan(SOURCE, split, items, convert_item, TIME_STEP, HISTORY_STEPS, FUTURE_STEPS, items_per_shard=512,
                       extra={"ego": "recording vehicle (track AV)"})
