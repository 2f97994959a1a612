"""nuScenes prediction challenge, read from the JSON tables directly (the devkit pins numpy < 2).

Files: ``<root>/<version>/{scene,sample,sample_annotation,instance,category,log}.json``,
``<root>/maps/prediction/prediction_scenes.json`` (scene name -> ``"<instance>_<sample>"``) and the
map expansion ``<root>/maps/expansion/<location>.json``.

Grid: keyframes at 2 Hz (0.5 s). The challenge gives 2 s of history and predicts 6 s: the devkit's
``get_past_for_agent(seconds=2)`` returns up to 4 past annotations, *not* counting the current one,
so the grid holds 4 past + the current step = 5 history steps, then 12 future steps (17 in all).
Step k is the k-th sample of the scene's ``prev`` / ``next`` chain counted from the current sample;
a sample whose timestamp is more than 0.25 s off ``k * 0.5 s`` leaves its step invalid (the devkit
also drops annotations outside its time window).

Agents: every instance annotated in any of those samples (partial tracks included). Types from the
category name: ``vehicle.bicycle`` / ``vehicle.motorcycle`` -> CYCLIST, other ``vehicle.*`` -> VEHICLE,
``human.pedestrian.*`` -> PEDESTRIAN, ``animal`` -> OTHER; ``movable_object.*`` and
``static_object.*`` are dropped unless ``include_static=True`` (OTHER). State: ``translation`` x, y;
heading = yaw of the ``rotation`` quaternion [w, x, y, z]; length, width = ``size`` [1], [0]
(measured: annotated boxes); velocity derived by *backward* differences of positions over 0.5 s,
or across up to 1.5 s where keyframes are missing (as the devkit's ``get_velocity_for_agent``,
which differences with the previous annotation and gives up beyond 1.5 s); a track's first cell in
the grid has no earlier annotation to difference with: velocity 0 (unknown). Focal = the pair's
instance, the only scored agent.

Ego: the recording vehicle, an agent of its own (track id ``ego``, a VEHICLE of 4.08 m x 1.73 m, the
fleet's Renault Zoe, as ScenarioNet's converter sizes it), at each step the ``ego_pose`` of that
sample's keyframe ``LIDAR_TOP`` sweep (``sample_data`` -> ``calibrated_sensor`` -> ``sensor``), the pose
the devkit and ScenarioNet give a sample: the ego frame's origin, the rear axle's midpoint.
``sample_data`` and ``ego_pose`` hold a record per sweep and image (GBs for v1.0-trainval): they are
streamed record by record and only the keyframe lidar poses kept. A version folder without these four
tables (a prediction-only copy), or a sample without a usable pose at the current step, keeps the
focal agent as ego, with a note; a bad pose record costs its own cell.

Map (required unless ``require_map=False``): from the map expansion, lane and lane-connector
centrelines from their ``arcline_path_3`` (sampled every metre), ``lane_divider`` and
``road_divider`` lines (LANE_BOUNDARY), ``drivable_area`` polygon outlines (ROAD_EDGE) and
``ped_crossing`` polygons (CROSSWALK), indexed once per location and process; a scenario keeps
those within ``map_radius`` (default 80 m) of the focal agent's current position.

Bad records: an annotation whose ``translation``, ``size`` or ``rotation`` is missing, not numbers,
NaN or infinite, or whose rotation is a zero quaternion (which would read as heading 0), costs its
own cell only: it is left out, with a note naming ``sample_annotation.json``, the record and its
token; when it is the focal agent's annotation in the pair's sample, that pair is skipped, naming
it. A record without ``instance_token`` / ``sample_token`` belongs to no pair: the tables are refused.

Splits: ``mini_train`` / ``mini_val`` (built in), ``train`` / ``train_val`` / ``val`` (the scene
lists of the nuScenes devkit, read from its ``nuscenes/utils/splits.py`` *as text* when the devkit is
installed, or from ``scene_split_file``: JSON ``{split: [scene names]}``; ``train_val`` is the first
200 scenes of train, ``train`` the rest, as in the devkit), and ``all`` (every pair of the version).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib.util
import json
import math
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rmp.data.readers import DatasetPlan, ReaderError
from rmp.data.readers.base import BOUNDARY, CROSSWALK, EDGE, LANE, PolylineIndex, check_sizes, closed, take_limit, unique_cells
from rmp.scenario import HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, Scenario, velocity_from_positions

SOURCE = "nuscenes"
TIME_STEP = 0.5
PAST_STEPS = 4
HISTORY_STEPS = PAST_STEPS + 1  # the current step included
FUTURE_STEPS = 12
TIME_TOLERANCE = 0.25  # s
MAX_VELOCITY_GAP = 3  # steps (1.5 s): the devkit's max_time_diff for velocities
DEFAULT_MAP_RADIUS = 80.0
NUM_IN_TRAIN_VAL = 200
ARC_SPACING = 1.0  # m between sampled centreline points
MINI_SPLITS = {
    "mini_train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "mini_val": ["scene-0103", "scene-0916"],
}
SPLITS = ("mini_train", "mini_val", "train", "train_val", "val", "all")
TABLES = ("scene", "sample", "sample_annotation", "instance", "category", "log")
EGO_TABLES = ("sensor", "calibrated_sensor", "sample_data", "ego_pose")
EGO_CHANNEL = "LIDAR_TOP"  # a sample's ego pose: its keyframe lidar sweep's (the devkit's, ScenarioNet's)
EGO_ID = "ego"  # no instance token (32 hex digits) can be this
EGO_SIZE = (4.08, 1.73)  # length, width m: the Renault Zoe of the nuScenes fleet
STREAM_CHUNK = 1 << 24  # characters read at a time from a streamed table


def agent_type(category: str) -> AgentType | None:
    """AgentType of a nuScenes category name; None for static objects (cones, barriers, debris...)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return AgentType.CYCLIST
    if category.startswith("vehicle."):
        return AgentType.VEHICLE
    if category.startswith("human.pedestrian"):
        return AgentType.PEDESTRIAN
    if category.startswith("animal"):
        return AgentType.OTHER
    return None


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad, about +z) of [..., 4] quaternions [w, x, y, z]."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ----------------------------------------------------------------------------- tables


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise ReaderError(f"{path}: nuScenes table not found")
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ReaderError(f"{path}: not valid JSON: {error}") from error


def _load_table(folder: Path, name: str) -> list[Any]:
    """The records of the table ``<folder>/<name>.json`` (a list, else a ``ReaderError``)."""
    rows = _load_json(folder / f"{name}.json")
    if not isinstance(rows, list):
        raise ReaderError(f"{folder / (name + '.json')}: expected a list of records")
    return rows


def iter_records(path: Path, chunk: int = STREAM_CHUNK) -> Iterator[tuple[int, Any]]:
    """(index, record) of a JSON table (a top-level array) read ``chunk`` characters at a time, so a
    table of GBs is never held whole; malformed JSON is a ``ReaderError`` naming the file and record."""
    if not path.is_file():
        raise ReaderError(f"{path}: nuScenes table not found")
    decoder = json.JSONDecoder()
    whitespace = " \t\n\r"
    with open(path, encoding="utf-8", errors="strict") as stream:
        try:
            buffer, position, done = stream.read(chunk), 0, False
        except UnicodeDecodeError as error:
            raise ReaderError(f"{path}: not valid JSON: {error}") from error

        def more() -> bool:  # appends the next chunk; False at the end of the file
            nonlocal buffer, position, done
            try:
                piece = stream.read(chunk)
            except UnicodeDecodeError as error:
                raise ReaderError(f"{path}: not valid JSON: {error}") from error
            done = not piece
            buffer, position = buffer[position:] + piece, 0
            return not done

        def token() -> str:  # the next character that is not whitespace ("" at the end of the file)
            nonlocal position
            while True:
                while position < len(buffer) and buffer[position] in whitespace:
                    position += 1
                if position < len(buffer) or not more():
                    return buffer[position] if position < len(buffer) else ""

        if token() != "[":
            raise ReaderError(f"{path}: not valid JSON: expected a list of records")
        position += 1
        index = 0
        if token() == "]":
            return
        while True:
            token()
            try:
                record, end = decoder.raw_decode(buffer, position)
            except json.JSONDecodeError as error:
                if not done and more():  # the record runs on into the next chunk
                    continue
                raise ReaderError(f"{path}: not valid JSON at record {index}: {error.msg}") from error
            position = end
            yield index, record
            index += 1
            separator = token()
            position += 1
            if separator == "]":
                return
            if separator != ",":
                raise ReaderError(f"{path}: not valid JSON after record {index - 1}: expected ',' or ']', found "
                                  f"{separator or 'the end of the file'!r}")


def has_ego_tables(folder: Path) -> bool:
    """Whether a version folder holds the tables of the ego poses (``EGO_TABLES``)."""
    return all((folder / f"{name}.json").is_file() for name in EGO_TABLES)


def load_ego_poses(folder: Path) -> dict[str, tuple[float, float, float] | str]:
    """Sample token -> the ego's (x, y, yaw) at that sample (its keyframe ``LIDAR_TOP`` sweep's
    ``ego_pose``), or why that pose cannot be used (naming the file and record)."""
    def lacks(name: str, k: int, record: Any, error: Exception) -> ReaderError:
        token = record.get("token") if isinstance(record, dict) else None
        return ReaderError(f"{folder / (name + '.json')}: record {k} (token {token}): lacks field {error}")

    lidar, calibrated = set(), set()
    for name, rows in (("sensor", _load_table(folder, "sensor")), ("calibrated_sensor", _load_table(folder, "calibrated_sensor"))):
        for k, record in enumerate(rows):
            try:
                if name == "sensor" and record["channel"] == EGO_CHANNEL:
                    lidar.add(record["token"])
                elif name == "calibrated_sensor" and record["sensor_token"] in lidar:
                    calibrated.add(record["token"])
            except (KeyError, TypeError) as error:
                raise lacks(name, k, record, error) from error
    pose_of: dict[str, str] = {}  # sample -> ego_pose token
    for k, record in iter_records(folder / "sample_data.json"):
        try:
            key, sensor, sample, pose = (record[field] for field in ("is_key_frame", "calibrated_sensor_token", "sample_token",
                                                                     "ego_pose_token"))
            if key is True and sensor in calibrated:
                pose_of[sample] = pose
        except (KeyError, TypeError) as error:
            raise lacks("sample_data", k, record, error) from error
    wanted = set(pose_of.values())
    poses: dict[str, tuple[float, float, float] | str] = {}
    path = folder / "ego_pose.json"
    for k, record in iter_records(path):
        token = record.get("token") if isinstance(record, dict) else None
        if token not in wanted:
            continue
        try:
            translation = np.asarray(record["translation"], dtype=np.float64)
            rotation = np.asarray(record["rotation"], dtype=np.float64)
            if translation.shape != (3,) or rotation.shape != (4,):
                raise ValueError(f"translation {translation.shape}, rotation {rotation.shape}; expected 3 and 4 numbers")
            if not (np.isfinite(translation).all() and np.isfinite(rotation).all()):
                raise ValueError("NaN or infinite")
            if np.linalg.norm(rotation) < 1e-6:
                raise ValueError(f"rotation {rotation.tolist()} is no rotation (a zero quaternion)")
        except (KeyError, TypeError, ValueError) as error:
            poses[token] = f"{path}: record {k} (token {token}): {'missing ' if isinstance(error, KeyError) else ''}{error}"
            continue
        poses[token] = (float(translation[0]), float(translation[1]), float(quaternion_yaw(rotation / np.linalg.norm(rotation))))
    return {sample: poses.get(pose, f"{path}: ego_pose {pose} of sample {sample} not found") for sample, pose in pose_of.items()}


@dataclasses.dataclass
class Tables:
    """The tables a prediction scenario needs, indexed by token. Annotation arrays: [A, ...]."""

    folder: Path
    sample_time: dict[str, float]  # s
    sample_prev: dict[str, str]
    sample_next: dict[str, str]
    sample_scene: dict[str, str]
    scene_location: dict[str, str]
    scene_names: dict[str, str]  # scene name -> token
    sample_annotations: dict[str, list[int]]
    ann_instance: list[str]
    translation: np.ndarray  # [A, 3] m
    size: np.ndarray  # [A, 3] w, l, h m
    rotation: np.ndarray  # [A, 4] w, x, y, z (unit)
    instance_category: dict[str, str]
    # annotation -> why it cannot be used (NaN, missing or non-numeric field, zero quaternion), naming the record
    bad_annotations: dict[int, str] = dataclasses.field(default_factory=dict)
    # sample -> the ego's (x, y, yaw) or why not (``load_ego_poses``); None: the folder holds no ego tables
    ego_poses: dict[str, tuple[float, float, float] | str] | None = None


def load_tables(root: str | os.PathLike, version: str) -> Tables:
    """Read and index the JSON tables of ``<root>/<version>`` (checked: fields, NaNs; a bad annotation
    record is kept aside in ``Tables.bad_annotations``, see ``_annotation_numbers``), and the ego poses
    (``load_ego_poses``) where the folder holds their tables."""
    folder = Path(root) / version
    raw = {name: _load_table(folder, name) for name in TABLES}
    try:
        logs = {r["token"]: r["location"] for r in raw["log"]}
        scenes = raw["scene"]
        scene_location = {s["token"]: logs.get(s["log_token"], "") for s in scenes}
        scene_names = {s["name"]: s["token"] for s in scenes}
        sample_time = {s["token"]: float(s["timestamp"]) * 1e-6 for s in raw["sample"]}
        sample_prev = {s["token"]: s["prev"] for s in raw["sample"]}
        sample_next = {s["token"]: s["next"] for s in raw["sample"]}
        sample_scene = {s["token"]: s["scene_token"] for s in raw["sample"]}
        categories = {c["token"]: c["name"] for c in raw["category"]}
        instance_category = {i["token"]: categories.get(i["category_token"], "") for i in raw["instance"]}
    except (KeyError, TypeError) as error:
        raise ReaderError(f"{folder}: a table record lacks field {error}") from error
    annotations = raw["sample_annotation"]
    path = folder / "sample_annotation.json"
    try:  # the instance and sample place a record; without them it belongs to no pair
        ann_instance = [a["instance_token"] for a in annotations]
        ann_sample = [a["sample_token"] for a in annotations]
    except (KeyError, TypeError) as error:
        k = next((k for k, a in enumerate(annotations)
                  if not isinstance(a, dict) or "instance_token" not in a or "sample_token" not in a), 0)
        token = annotations[k].get("token") if isinstance(annotations[k], dict) else None
        raise ReaderError(f"{path}: record {k} (token {token}): malformed annotation record (no instance_token "
                          "or sample_token, so it belongs to no pair)") from error
    translation, size, rotation, bad = _annotation_numbers(annotations, path)
    sample_annotations: dict[str, list[int]] = {}
    for k, sample in enumerate(ann_sample):
        sample_annotations.setdefault(sample, []).append(k)
    ego_poses = load_ego_poses(folder) if has_ego_tables(folder) else None
    return Tables(folder, sample_time, sample_prev, sample_next, sample_scene, scene_location, scene_names,
                  sample_annotations, ann_instance, translation, size, rotation, instance_category, bad, ego_poses)


def _annotation_numbers(annotations: list[Any], path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, str]]:
    """``translation`` [A, 3], ``size`` [A, 3], unit ``rotation`` [A, 4] of the annotation records and the
    bad ones (record index -> why, naming the file, record and token): a missing, non-numeric, NaN or
    infinite field, or a rotation that is no quaternion (norm 0: it would read as heading 0). A bad
    record's numbers are 0; it costs only the cells it would fill (``build_scenario``)."""
    fields = {"translation": 3, "size": 3, "rotation": 4}
    arrays = {name: np.zeros((len(annotations), width)) for name, width in fields.items()}
    bad: dict[int, str] = {}
    try:  # every record sound: one conversion per field
        for name, width in fields.items():
            arrays[name] = np.array([a[name] for a in annotations], dtype=np.float64).reshape(len(annotations), width)
    except (KeyError, TypeError, ValueError):
        for k, record in enumerate(annotations):
            for name, width in fields.items():
                try:
                    values = np.array(record[name], dtype=np.float64)
                    if values.shape != (width,):
                        raise ValueError(f"{values.shape[0] if values.ndim == 1 else values.shape} values, expected {width}")
                    arrays[name][k] = values
                except (KeyError, TypeError, ValueError) as error:
                    what = "missing" if isinstance(error, KeyError) else f"{str(record[name])[:60]!r} is not {width} numbers"
                    bad.setdefault(k, f"{name} {what}")
    translation, size, rotation = arrays["translation"], arrays["size"], arrays["rotation"]
    for name, values in arrays.items():
        for k in np.flatnonzero(~np.isfinite(values).all(axis=1)).tolist():
            bad.setdefault(k, f"{name} {values[k].tolist()} is NaN or infinite")
    norm = np.linalg.norm(rotation, axis=1)
    for k in np.flatnonzero(norm < 1e-6).tolist():  # [0, 0, 0, 0] gives yaw 0: a heading nobody measured
        bad.setdefault(k, f"rotation {rotation[k].tolist()} is no rotation (a zero quaternion)")
    rotation = rotation / np.where(norm < 1e-6, 1.0, norm)[:, None]  # a unit one is unchanged
    for k in bad:
        translation[k], size[k], rotation[k] = 0.0, 0.0, (1.0, 0.0, 0.0, 0.0)
        token = annotations[k].get("token") if isinstance(annotations[k], dict) else None
        bad[k] = f"{path}: record {k} (token {token}): {bad[k]}"
    return translation, size, rotation, bad


@functools.lru_cache(maxsize=2)
def _tables(root: str, version: str) -> Tables:  # once per process
    return load_tables(root, version)


def find_version(root: str | os.PathLike) -> str:
    """The table folder under ``root``: the one of v1.0-trainval, v1.0-mini, v1.0-test that exists."""
    for version in ("v1.0-trainval", "v1.0-mini", "v1.0-test"):
        if (Path(root) / version / "sample_annotation.json").is_file():
            return version
    raise ReaderError(f"{root}: no v1.0-trainval / v1.0-mini / v1.0-test folder with sample_annotation.json")


# ----------------------------------------------------------------------------- map


def arcline_points(path: dict[str, Any], spacing: float = ARC_SPACING) -> np.ndarray:
    """Sample one ``arcline_path_3`` record (start pose, three L/S/R segments) every ``spacing`` m: [P, 2]."""
    x, y, yaw = (float(v) for v in path["start_pose"])
    radius = float(path["radius"])
    points = [(x, y)]
    for letter, length in zip(path["shape"], path["segment_length"]):
        length = float(length)
        if length <= 0:
            continue
        count = max(int(math.ceil(length / spacing)), 1)
        ds = length / count
        turn = {"L": 1.0, "R": -1.0, "S": 0.0}.get(letter)
        if turn is None:
            raise ValueError(f"arcline shape letter {letter!r}, expected L, S or R")
        for _ in range(count):
            if turn == 0.0 or radius <= 0:
                x, y = x + ds * math.cos(yaw), y + ds * math.sin(yaw)
            else:
                new_yaw = yaw + turn * ds / radius
                x += turn * radius * (math.sin(new_yaw) - math.sin(yaw))
                y -= turn * radius * (math.cos(new_yaw) - math.cos(yaw))
                yaw = new_yaw
            points.append((x, y))
    return np.asarray(points, dtype=np.float64)


def read_map(path: str | os.PathLike) -> tuple[list[np.ndarray], list[int]]:
    """Polylines ([P, 2] m, global frame) and ``PolylineType`` of one map-expansion JSON."""
    path = Path(path)
    payload = _load_json(path) if path.is_file() else None
    if payload is None:
        raise ReaderError(f"{path}: nuScenes map expansion not found")
    if not isinstance(payload, dict) or "node" not in payload:
        raise ReaderError(f"{path}: not a nuScenes map expansion (no 'node' layer)")
    try:
        nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in payload["node"]}
        lines_by_token = {l["token"]: l["node_tokens"] for l in payload.get("line", [])}
        polygons = {p["token"]: p["exterior_node_tokens"] for p in payload.get("polygon", [])}

        def coords(tokens: list[str]) -> np.ndarray:
            return np.asarray([nodes[t] for t in tokens], dtype=np.float64).reshape(-1, 2)

        lines: list[np.ndarray] = []
        types: list[int] = []
        arclines = payload.get("arcline_path_3", {})
        for record in list(payload.get("lane", [])) + list(payload.get("lane_connector", [])):
            parts = [arcline_points(p) for p in arclines.get(record["token"], [])]
            if parts:
                lines.append(np.concatenate([parts[0]] + [p[1:] for p in parts[1:]]))
                types.append(LANE)
        for layer in ("lane_divider", "road_divider"):
            for record in payload.get(layer, []):
                lines.append(coords(lines_by_token[record["line_token"]]))
                types.append(BOUNDARY)
        for record in payload.get("drivable_area", []):
            for token in record.get("polygon_tokens", []):
                lines.append(closed(coords(polygons[token])))
                types.append(EDGE)
        for record in payload.get("ped_crossing", []):
            lines.append(closed(coords(polygons[record["polygon_token"]])))
            types.append(CROSSWALK)
    except (KeyError, TypeError, ValueError) as error:
        raise ReaderError(f"{path}: malformed map record: {error!r}") from error
    for k, line in enumerate(lines):
        if not np.isfinite(line).all():
            raise ReaderError(f"{path}: NaN coordinate in polyline {k}")
    return lines, types


@functools.lru_cache(maxsize=4)
def _map_index(path: str) -> PolylineIndex:  # once per location and process
    lines, types = read_map(path)
    return PolylineIndex(lines, types)


# ----------------------------------------------------------------------------- scenarios


def _chain(tables: Tables, sample: str) -> list[str | None]:
    """Sample tokens of steps -4..12 around ``sample`` (None past the scene's ends or off the 2 Hz grid)."""
    steps: list[str | None] = [None] * (HISTORY_STEPS + FUTURE_STEPS)
    t0 = tables.sample_time[sample]
    steps[PAST_STEPS] = sample
    token = sample
    for k in range(PAST_STEPS - 1, -1, -1):
        token = tables.sample_prev.get(token, "") if token else ""
        steps[k] = token or None
    token = sample
    for k in range(HISTORY_STEPS, HISTORY_STEPS + FUTURE_STEPS):
        token = tables.sample_next.get(token, "") if token else ""
        steps[k] = token or None
    for k, token in enumerate(steps):
        if token is not None:
            offset = tables.sample_time[token] - t0
            if abs(offset - (k - PAST_STEPS) * TIME_STEP) > TIME_TOLERANCE:
                steps[k] = None
    return steps


def _ego_cells(tables: Tables, steps: list[str | None], where: str) -> tuple[dict[int, tuple[float, float, float]] | None, list[str]]:
    """The ego's (x, y, yaw) at the grid steps that have a usable pose, and a note per step whose sample
    has none; None when the tables hold no ego poses (the focal agent is the ego)."""
    if tables.ego_poses is None:
        return None, []
    cells: dict[int, tuple[float, float, float]] = {}
    notes: list[str] = []
    for k, token in enumerate(steps):
        if token is None:
            continue
        pose = tables.ego_poses.get(token, f"no {EGO_CHANNEL} keyframe of sample {token} in {tables.folder / 'sample_data.json'}")
        if isinstance(pose, str):
            notes.append(f"{where}: ego pose at step {k}: {pose}; that cell is left invalid")
        else:
            cells[k] = pose
    return cells, notes


def build_scenario(
    tables: Tables,
    instance: str,
    sample: str,
    map_root: str | os.PathLike | None,
    *,
    map_radius: float | None = DEFAULT_MAP_RADIUS,
    include_static: bool = False,
    require_map: bool = True,
) -> Scenario:
    """The scenario of one (instance, sample) prediction pair, in the global frame."""
    where = f"{tables.folder}: pair {instance}_{sample}"
    if sample not in tables.sample_time:
        raise ReaderError(f"{where}: sample not in sample.json")
    steps = _chain(tables, sample)
    cells: list[tuple[int, int]] = []  # (annotation, step)
    for k, token in enumerate(steps):
        if token is not None:
            cells += [(a, k) for a in tables.sample_annotations.get(token, [])]
    ids: dict[str, int] = {}
    kinds: list[int] = []
    rows, cols, anns = [], [], []
    dropped: list[str] = []  # notes: the bad annotation records left out
    for ann, k in cells:
        inst = tables.ann_instance[ann]
        kind = agent_type(tables.instance_category.get(inst, ""))
        if kind is None:
            if not include_static and inst != instance:
                continue
            kind = AgentType.OTHER
        if ann in tables.bad_annotations:  # costs its own cell only
            if inst == instance and k == PAST_STEPS:
                raise ReaderError(f"{where}: the focal agent's annotation in the sample cannot be used: "
                                  f"{tables.bad_annotations[ann]}")
            dropped.append(f"{tables.bad_annotations[ann]}; that annotation is left out (its cell invalid)")
            continue
        if inst not in ids:
            ids[inst] = len(ids)
            kinds.append(int(kind))
        rows.append(ids[inst])
        cols.append(k)
        anns.append(ann)
    if instance not in ids or not any(c == PAST_STEPS and r == ids[instance] for r, c in zip(rows, cols)):
        raise ReaderError(f"{where}: no focal agent: the instance has no annotation in the sample")
    annotated, total = len(ids), HISTORY_STEPS + FUTURE_STEPS
    ego_cells, ego_notes = _ego_cells(tables, steps, where)
    if ego_cells is not None:
        ids[EGO_ID] = annotated
        kinds.append(int(AgentType.VEHICLE))
    n = len(ids)
    rows_a, cols_a, anns_a = np.asarray(rows), np.asarray(cols), np.asarray(anns)
    numbers = np.concatenate([tables.translation[anns_a], tables.rotation[anns_a], tables.size[anns_a]], axis=1)
    names = [None] * n
    for inst, r in ids.items():
        names[r] = inst
    keep = unique_cells(rows_a, cols_a, numbers, f"{where} (sample_annotation.json)", names,
                        lambda i: f"annotation #{int(anns_a[i])}")
    rows_a, cols_a, anns_a = rows_a[keep], cols_a[keep], anns_a[keep]
    states = np.zeros((n, total, 7), dtype=np.float64)
    valid = np.zeros((n, total), dtype=bool)
    states[rows_a, cols_a, X] = tables.translation[anns_a, 0]
    states[rows_a, cols_a, Y] = tables.translation[anns_a, 1]
    states[rows_a, cols_a, HEADING] = quaternion_yaw(tables.rotation[anns_a])
    states[rows_a, cols_a, LENGTH] = tables.size[anns_a, 1]
    states[rows_a, cols_a, WIDTH] = tables.size[anns_a, 0]
    valid[rows_a, cols_a] = True
    if ego_cells is not None:
        for k, (x, y, yaw) in ego_cells.items():
            states[annotated, k, [X, Y, HEADING, LENGTH, WIDTH]] = (x, y, yaw, *EGO_SIZE)
            valid[annotated, k] = True
    states[..., [VX, VY]] = velocity_from_positions(states[..., [X, Y]], valid, TIME_STEP, max_gap=MAX_VELOCITY_GAP)
    track_ids = np.asarray(list(ids))
    notes = dropped + ego_notes + check_sizes(states, valid, np.asarray(kinds, dtype=np.int8), track_ids)
    states[~valid] = 0.0
    focal = ids[instance]
    ego = focal
    if ego_cells is not None and valid[annotated, PAST_STEPS]:
        ego = annotated
    elif ego_cells is not None:
        notes.append(f"{where}: no ego pose at the current sample; the focal agent stands in as ego")
    scored = np.zeros(n, dtype=bool)
    scored[focal] = True

    location = tables.scene_location.get(tables.sample_scene.get(sample, ""), "")
    map_file = Path(map_root if map_root is not None else tables.folder.parent) / "maps" / "expansion" / f"{location}.json"
    if map_file.is_file() or require_map:
        index = _map_index(str(map_file))
        map_points, map_valid, map_type = index.query(states[focal, PAST_STEPS, X], states[focal, PAST_STEPS, Y], map_radius)
    else:
        map_points, map_valid, map_type = np.zeros((0, 1, 2), np.float32), np.zeros((0, 1), bool), np.zeros(0, np.int8)
    return Scenario(
        scenario_id=f"{instance}_{sample}",
        source=SOURCE,
        states=states.astype(np.float32),
        valid=valid,
        agent_type=np.asarray(kinds, dtype=np.int8),
        track_ids=track_ids,
        ego_index=ego,
        focal_index=focal,
        scored=scored,
        history_steps=HISTORY_STEPS,
        future_steps=FUTURE_STEPS,
        time_step=TIME_STEP,
        map_points=map_points,
        map_valid=map_valid,
        map_type=map_type,
        metadata={"location": location, "instance_token": instance, "sample_token": sample,
                  "timestamp": tables.sample_time[sample], "notes": notes},
    )


def read_pair(root: str | os.PathLike, pair: str, version: str | None = None, **options: Any) -> Scenario:
    """One ``"<instance>_<sample>"`` pair of the dataset at ``root`` (tables cached per process)."""
    version = version or find_version(root)
    instance, _, sample = pair.partition("_")
    return build_scenario(_tables(str(root), version), instance, sample, root, **options)


# ----------------------------------------------------------------------------- splits


def devkit_scene_lists() -> dict[str, list[str]]:
    """Scene-name lists of the installed nuScenes devkit's ``utils/splits.py``, read without importing it."""
    try:
        spec = importlib.util.find_spec("nuscenes")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        return {}
    source = Path(list(spec.submodule_search_locations)[0]) / "utils" / "splits.py"
    if not source.is_file():
        return {}
    lists: dict[str, list[str]] = {}
    for node in ast.parse(source.read_text()).body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.List) and len(node.targets) == 1:
            target = node.targets[0]
            if isinstance(target, ast.Name):
                try:
                    lists[target.id] = [str(v) for v in ast.literal_eval(node.value)]
                except ValueError:
                    continue
    return lists


def split_scenes(split: str, scene_split_file: str | os.PathLike | None = None) -> list[str] | None:
    """Scene names of a prediction split (None for ``all``)."""
    if split == "all":
        return None
    if split in MINI_SPLITS:
        return MINI_SPLITS[split]
    base = "train" if split in ("train", "train_val") else split
    lists: dict[str, list[str]] = {}
    if scene_split_file is not None:
        loaded = _load_json(Path(scene_split_file))
        if not isinstance(loaded, dict):
            raise ReaderError(f"{scene_split_file}: expected {{split: [scene names]}}")
        lists = {str(k): list(v) for k, v in loaded.items()}
    else:
        lists = devkit_scene_lists()
    if base not in lists:
        raise ReaderError(f"nuScenes split {split!r} needs the scene lists: install the nuscenes devkit (only its "
                          f"splits.py is read, not imported) or pass scene_split_file=JSON {{'{base}': [...]}}")
    scenes = lists[base]
    if split == "train":
        return scenes[NUM_IN_TRAIN_VAL:]
    if split == "train_val":
        return scenes[:NUM_IN_TRAIN_VAL]
    return scenes


# ----------------------------------------------------------------------------- batch


@dataclasses.dataclass(frozen=True)
class PairItem:
    """One work unit: an (instance, sample) pair of the dataset at ``root``."""

    root: str
    version: str
    instance: str
    sample: str
    map_radius: float | None = DEFAULT_MAP_RADIUS
    include_static: bool = False
    require_map: bool = True

    def __str__(self) -> str:
        return f"{self.root}/{self.version}#{self.instance}_{self.sample}"


def convert_item(item: PairItem) -> Iterator[Scenario]:
    """``write_cache`` convert function: one pair -> one scenario (tables loaded once per process)."""
    tables = _tables(item.root, item.version)
    yield build_scenario(tables, item.instance, item.sample, item.root, map_radius=item.map_radius,
                         include_static=item.include_static, require_map=item.require_map)


def plan(
    in_dir: Path,
    split: str,
    limit: int | None = None,
    version: str | None = None,
    map_radius: float | None = DEFAULT_MAP_RADIUS,
    include_static: bool = False,
    require_map: bool = True,
    scene_split_file: str | os.PathLike | None = None,
    **_: Any,
) -> DatasetPlan:
    """Work items: the pairs of ``maps/prediction/prediction_scenes.json`` for the split's scenes (file order)."""
    if split not in SPLITS:
        raise ReaderError(f"unknown nuScenes prediction split {split!r}; expected one of {list(SPLITS)}")
    version = version or find_version(in_dir)
    mapping = _load_json(Path(in_dir) / "maps" / "prediction" / "prediction_scenes.json")
    if not isinstance(mapping, dict):
        raise ReaderError(f"{in_dir}/maps/prediction/prediction_scenes.json: expected {{scene name: [pairs]}}")
    scenes = split_scenes(split, scene_split_file)
    if scenes is None:
        present = set(json_names(Path(in_dir) / version / "scene.json"))
        scenes = [name for name in mapping if name in present]
    items: list[PairItem] = []
    for scene in scenes:
        for pair in mapping.get(scene, []):
            instance, _, sample = str(pair).partition("_")
            items.append(PairItem(str(in_dir), version, instance, sample, map_radius, include_static, require_map))
    if not items:
        raise ReaderError(f"{in_dir}: no prediction pairs for split {split!r} in version {version}")
    return DatasetPlan(SOURCE, split, take_limit(items, limit), convert_item, TIME_STEP, HISTORY_STEPS, FUTURE_STEPS,
                       items_per_shard=512, extra={"version": version, "ego": (
                           f"recording vehicle ({EGO_CHANNEL} keyframe ego_pose)" if has_ego_tables(Path(in_dir) / version)
                           else "focal agent (no sensor / calibrated_sensor / sample_data / ego_pose tables)")})


def json_names(path: Path) -> list[str]:
    rows = _load_json(path)
    return [str(r.get("name")) for r in rows if isinstance(r, dict)]
