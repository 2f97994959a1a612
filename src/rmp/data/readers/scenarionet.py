"""ScenarioNet (MetaDrive scenario description) folders: ``dataset_summary.pkl``, ``dataset_mapping.pkl``, ``sd_*.pkl``.

Security: ScenarioNet stores Python pickles, and unpickling runs code. This reader unpickles only
files inside the folder the user names as their own data (``IN``): the summary, the mapping and
the scenario files the mapping points to, each checked to lie inside that folder (no ``..`` or
absolute paths from the mapping, no symlinks out). Never point it at pickles you did not make or
download from a source you trust.

Grid: ``metadata.sample_rate`` seconds per step; the current step is ``metadata.current_time_index``
(Waymo: 10 -> 11 history steps incl. the current, 80 future at 0.1 s). The horizons of a cache
come from the first scenario of the split; a scenario with another ``current_time_index`` or
``length`` is aligned on its current step and cut or padded with invalid cells. Where the
metadata has no ``current_time_index``, pass ``current_time_index=`` (an error otherwise).

Agents: every track (``state.valid`` marks its cells); types VEHICLE, PEDESTRIAN, CYCLIST, others
(TRAFFIC_CONE, ...) -> OTHER. State: ``position`` x, y, ``heading``, ``velocity``, ``length``,
``width``. Ego: ``metadata.sdc_id``; scored: ``tracks_to_predict`` (else the ego); focal: the first
of ``tracks_to_predict`` (else the ego).

Map: ``map_features`` LANE_* -> LANE_CENTERLINE (``polyline``), ROAD_LINE_* -> LANE_BOUNDARY,
ROAD_EDGE_* and BOUNDARY_* -> ROAD_EDGE, CROSSWALK -> CROSSWALK (closed ``polygon``); stop signs,
speed bumps and driveways are dropped. A scenario keeps the polylines within ``map_radius``
(default 150 m) of the focal agent's current position.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rmp.data.readers import DatasetPlan, ReaderError
from rmp.data.readers.base import BOUNDARY, CROSSWALK, EDGE, LANE, PolylineIndex, closed, take_limit
from rmp.scenario import HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, Scenario

SOURCE = "scenarionet"
SUMMARY = "dataset_summary.pkl"
MAPPING = "dataset_mapping.pkl"
DEFAULT_MAP_RADIUS = 150.0
AGENT_TYPES = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST}


def polyline_type(kind: str) -> int | None:
    """``PolylineType`` of a MetaDrive map feature type string; None for features that are not polylines we keep."""
    kind = str(kind).upper()
    if kind.startswith("LANE"):
        return LANE
    if kind.startswith("ROAD_LINE"):
        return BOUNDARY
    if kind.startswith("ROAD_EDGE") or kind.startswith("BOUNDARY"):
        return EDGE
    if kind == "CROSSWALK":
        return CROSSWALK
    return None


# ----------------------------------------------------------------------------- trusted pickle loading


def _inside(root: Path, path: Path) -> Path:
    resolved = path.resolve()
    if resolved != root and root not in resolved.parents:
        raise ReaderError(f"{path}: outside the data folder {root}; refusing to unpickle it")
    return resolved


def load_pickle(root: str | os.PathLike, relative: str | os.PathLike) -> Any:
    """Unpickle ``root / relative``, only if it resolves inside ``root`` (the user's own data folder)."""
    base = Path(root).resolve()
    relative = Path(relative)
    if relative.is_absolute() or ".." in relative.parts:
        raise ReaderError(f"{relative}: not a path inside {base}; refusing to unpickle it")
    path = _inside(base, base / relative)
    if not path.is_file():
        raise ReaderError(f"{path}: file not found")
    try:
        with open(path, "rb") as handle:
            return pickle.load(handle)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as error:
        raise ReaderError(f"{path}: not a readable scenario pickle: {type(error).__name__}: {error}") from error


def read_index(root: str | os.PathLike) -> tuple[dict[str, Any], dict[str, str]]:
    """(summary: file name -> metadata, mapping: file name -> sub-folder) of a ScenarioNet folder."""
    summary = load_pickle(root, SUMMARY)
    mapping = load_pickle(root, MAPPING)
    if not isinstance(summary, dict) or not isinstance(mapping, dict):
        raise ReaderError(f"{root}: {SUMMARY} and {MAPPING} must hold dicts keyed by scenario file name")
    return summary, mapping


# ----------------------------------------------------------------------------- scenarios


def _array(value: Any, where: str, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ReaderError(f"{where}: not numeric: {error}") from error
    return array


def horizons_of(metadata: dict[str, Any], length: int, current_time_index: int | None = None) -> tuple[float, int, int]:
    """(time_step s, history_steps incl. the current, future_steps) of one scenario's metadata."""
    rate = metadata.get("sample_rate")
    current = metadata.get("current_time_index", current_time_index)
    if rate is None or float(rate) <= 0:
        raise ReaderError(f"metadata sample_rate {rate!r} is not a positive number of seconds")
    if current is None:
        raise ReaderError("metadata has no current_time_index; pass current_time_index= to the reader")
    current = int(current)
    if not 0 <= current < length:
        raise ReaderError(f"current_time_index {current} outside 0..{length - 1}")
    return float(rate), current + 1, length - current - 1


def build_scenario(
    data: dict[str, Any],
    where: str,
    *,
    history_steps: int | None = None,
    future_steps: int | None = None,
    current_time_index: int | None = None,
    map_radius: float | None = DEFAULT_MAP_RADIUS,
) -> Scenario:
    """One scenario description dict -> ``Scenario`` (``where`` names the file in errors).

    ``history_steps`` / ``future_steps`` fix the grid (default: the scenario's own).
    """
    if not isinstance(data, dict):
        raise ReaderError(f"{where}: a scenario must be a dict, got {type(data).__name__}")
    try:
        metadata, tracks, features = data["metadata"], data["tracks"], data.get("map_features", {})
    except KeyError as error:
        raise ReaderError(f"{where}: scenario lacks {error}") from error
    if not tracks:
        raise ReaderError(f"{where}: no tracks")
    lengths = {len(np.asarray(t["state"]["valid"]).reshape(-1)) for t in tracks.values()}
    length = int(data.get("length", max(lengths)))
    try:
        time_step, own_history, own_future = horizons_of(metadata, length, current_time_index)
    except ReaderError as error:
        raise ReaderError(f"{where}: {error}") from None
    history = own_history if history_steps is None else history_steps
    future = own_future if future_steps is None else future_steps
    total = history + future
    # grid step k <-> source index k + shift (the current steps line up)
    shift = own_history - history

    ids = list(tracks)
    n = len(ids)
    states = np.zeros((n, total, 7), dtype=np.float64)
    valid = np.zeros((n, total), dtype=bool)
    agent_type = np.zeros(n, dtype=np.int8)
    for i, track_id in enumerate(ids):
        track = tracks[track_id]
        at = f"{where}: track {track_id}"
        try:
            state = track["state"]
            src_valid = np.asarray(state["valid"]).reshape(-1).astype(bool)
            t = len(src_valid)
            position = _array(state["position"], at).reshape(t, -1)
            heading = _array(state["heading"], at).reshape(t)
            velocity = _array(state["velocity"], at).reshape(t, 2)
            size_l = _array(state["length"], at).reshape(t)
            size_w = _array(state["width"], at).reshape(t)
        except (KeyError, ValueError, TypeError) as error:
            raise ReaderError(f"{at}: malformed state ({type(error).__name__}: {error})") from error
        agent_type[i] = int(AGENT_TYPES.get(str(track.get("type", "")).upper(), AgentType.OTHER))
        source_index = np.arange(total) + shift
        inside = (source_index >= 0) & (source_index < t)
        cells = np.flatnonzero(inside)
        src = source_index[cells]
        ok = src_valid[src]
        cells, src = cells[ok], src[ok]
        block = np.stack([position[src, 0], position[src, 1], heading[src], velocity[src, 0], velocity[src, 1],
                          size_l[src], size_w[src]], axis=1)
        if not np.isfinite(block).all():
            bad = int(src[~np.isfinite(block).all(axis=1)][0])
            raise ReaderError(f"{at}: NaN state at step {bad}")
        states[i, cells] = block
        valid[i, cells] = True
    where_id = {str(k): i for k, i in zip(ids, range(n))}
    sdc = str(metadata.get("sdc_id", ""))
    predict = [str(k) for k in (metadata.get("tracks_to_predict") or {})]
    predict = [k for k in predict if k in where_id]
    if sdc not in where_id and not predict:
        raise ReaderError(f"{where}: no focal agent: neither sdc_id {sdc!r} nor tracks_to_predict name a track")
    ego = where_id.get(sdc, where_id[predict[0]] if predict else 0)
    focal = where_id[predict[0]] if predict else ego
    scored = np.zeros(n, dtype=bool)
    scored[[where_id[k] for k in predict] or [ego]] = True
    if not valid[focal].any():
        raise ReaderError(f"{where}: the focal agent has no valid state")

    lines, types = [], []
    for key, feature in (features or {}).items():
        kind = polyline_type(feature.get("type", "")) if isinstance(feature, dict) else None
        if kind is None:
            continue
        raw = feature.get("polygon") if kind == CROSSWALK else feature.get("polyline")
        if raw is None:
            raw = feature.get("polyline") if kind == CROSSWALK else None
        if raw is None:
            continue
        points = _array(raw, f"{where}: map feature {key}")
        if points.ndim != 2 or points.shape[1] < 2:
            raise ReaderError(f"{where}: map feature {key}: points have shape {points.shape}, expected [P, 2 or 3]")
        points = points[:, :2]
        if not np.isfinite(points).all():
            raise ReaderError(f"{where}: map feature {key}: NaN coordinate")
        lines.append(closed(points) if kind == CROSSWALK else points)
        types.append(kind)
    current = history - 1
    steps = np.flatnonzero(valid[focal, : current + 1])
    step = int(steps[-1]) if len(steps) else int(np.flatnonzero(valid[focal])[0])
    index = PolylineIndex(lines, types)
    map_points, map_valid, map_type = index.query(states[focal, step, X], states[focal, step, Y], map_radius)
    states[~valid] = 0.0
    return Scenario(
        scenario_id=str(data.get("id", metadata.get("scenario_id", where))),
        source=SOURCE,
        states=states.astype(np.float32),
        valid=valid,
        agent_type=agent_type,
        track_ids=np.asarray([str(k) for k in ids]),
        ego_index=ego,
        focal_index=focal,
        scored=scored,
        history_steps=history,
        future_steps=future,
        time_step=time_step,
        map_points=map_points,
        map_valid=map_valid,
        map_type=map_type,
        metadata={"dataset": str(metadata.get("dataset", "")), "file": where},
    )


def read_scenario(root: str | os.PathLike, file_name: str, mapping: dict[str, str] | None = None, **options: Any) -> Scenario:
    """Read ``<root>/<mapping[file_name]>/<file_name>`` (mapping default: the folder's own)."""
    if mapping is None:
        mapping = read_index(root)[1]
    relative = Path(str(mapping.get(file_name, ""))) / file_name
    data = load_pickle(root, relative)
    return build_scenario(data, str(Path(root) / relative), **options)


# ----------------------------------------------------------------------------- batch


@dataclasses.dataclass(frozen=True)
class ScenarioItem:
    """One work unit: a scenario pickle inside the user's data folder ``root`` and the grid it goes on."""

    root: str
    relative: str
    history_steps: int
    future_steps: int
    current_time_index: int | None = None
    map_radius: float | None = DEFAULT_MAP_RADIUS

    def __str__(self) -> str:
        return str(Path(self.root) / self.relative)


def convert_item(item: ScenarioItem) -> Iterator[Scenario]:
    """``write_cache`` convert function: one pickle -> one scenario."""
    data = load_pickle(item.root, item.relative)
    yield build_scenario(data, str(item), history_steps=item.history_steps, future_steps=item.future_steps,
                         current_time_index=item.current_time_index, map_radius=item.map_radius)


def plan(
    in_dir: Path,
    split: str,
    limit: int | None = None,
    current_time_index: int | None = None,
    map_radius: float | None = DEFAULT_MAP_RADIUS,
    **_: Any,
) -> DatasetPlan:
    """Work items: every file of ``dataset_summary.pkl`` (its order). ``split`` is a label only:
    a ScenarioNet folder is one split (``in_dir/<split>`` is used when that folder exists)."""
    root = Path(in_dir) / split if (Path(in_dir) / split / SUMMARY).is_file() else Path(in_dir)
    summary, mapping = read_index(root)
    names = take_limit(list(summary), limit)
    if not names:
        raise ReaderError(f"{root}: {SUMMARY} lists no scenarios")
    first = summary[names[0]]
    if not isinstance(first, dict):
        raise ReaderError(f"{root / SUMMARY}: entry {names[0]!r} is not a metadata dict")
    length = first.get("track_length") or (len(first["ts"]) if first.get("ts") is not None else None)
    if length is None:
        length = len(np.asarray(load_pickle(root, Path(str(mapping.get(names[0], ""))) / names[0])["metadata"]["ts"]))
    try:
        time_step, history, future = horizons_of(first, int(length), current_time_index)
    except ReaderError as error:
        raise ReaderError(f"{root / SUMMARY}: {names[0]}: {error}") from None
    items = [ScenarioItem(str(root), str(Path(str(mapping.get(name, ""))) / name), history, future, current_time_index, map_radius)
             for name in names]
    return DatasetPlan(SOURCE, split, items, convert_item, time_step, history, future, items_per_shard=256,
                       extra={"dataset": str(first.get("dataset", ""))})
