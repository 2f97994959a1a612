"""Writers of small dataset files in the sources' exact on-disk layouts (see /work/shared/FORMATS.md).

Agents move on straight lines at constant velocity, so tests know every value: agent ``k`` of a
fixture starts at ``start`` and moves by ``velocity * time_step`` per step. Used by the reader tests
and by ``benchmarks/readers.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class Track:
    """A synthetic agent: position (m) at step 0 of its range, velocity (m/s), steps [first, last]."""

    track_id: str
    kind: str
    start: tuple[float, float]
    velocity: tuple[float, float]
    first: int = 0
    last: int = 10**9

    def position(self, step: int, time_step: float) -> tuple[float, float]:
        return (self.start[0] + self.velocity[0] * step * time_step, self.start[1] + self.velocity[1] * step * time_step)

    @property
    def heading(self) -> float:
        return math.atan2(self.velocity[1], self.velocity[0])

    def steps(self, count: int) -> range:
        return range(max(self.first, 0), min(self.last, count - 1) + 1)


# ----------------------------------------------------------------------------- Argoverse 1

AV1_AV = "00000000-0000-0000-0000-000000000000"


def av1_tracks(seed: int = 0, others: int = 3) -> list[Track]:
    rng = np.random.default_rng(seed)
    base = (2100.0 + 10 * seed % 50, 700.0)
    tracks = [
        Track(AV1_AV, "AV", (base[0], base[1] - 3.0), (10.0, 0.0)),
        Track("00000000-0000-0000-0000-000000012345", "AGENT", base, (8.0, 1.0)),
    ]
    for k in range(others):
        first = int(rng.integers(0, 10)) if k % 2 else 0
        last = int(rng.integers(30, 50)) if k % 2 else 49
        tracks.append(
            Track(f"00000000-0000-0000-0000-0000000{20000 + k:05d}", "OTHERS",
                  (base[0] + float(rng.uniform(-30, 30)), base[1] + float(rng.uniform(-30, 30))),
                  (float(rng.uniform(-8, 8)), float(rng.uniform(-8, 8))), first, last)
        )
    return tracks


def write_av1_csv(path: Path, tracks: list[Track], steps: int = 50, city: str = "PIT", t0: float = 315968193.3963) -> Path:
    """``TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME``, rows grouped by timestamp as in the release."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for step in range(steps):
        stamp = t0 + 0.1 * step
        for track in tracks:
            if step in track.steps(steps):
                x, y = track.position(step, 0.1)
                lines.append(f"{stamp!r},{track.track_id},{track.kind},{x!r},{y!r},{city}")
    path.write_text("\n".join(lines) + "\n")
    return path


def av1_lanes(center: tuple[float, float] = (2100.0, 700.0), count: int = 12) -> list[np.ndarray]:
    """Straight eastbound lanes of 10 nodes, 4 m apart, around ``center``, plus one far away."""
    lanes = []
    for k in range(count):
        y = center[1] - 24.0 + 4.0 * k
        xs = np.linspace(center[0] - 40.0, center[0] + 50.0, 10)
        lanes.append(np.stack([xs, np.full(10, y)], axis=1))
    lanes.append(np.stack([np.linspace(0.0, 30.0, 10), np.zeros(10)], axis=1))  # far from the scene
    return lanes


def write_av1_map(map_dir: Path, city: str = "PIT", lanes: list[np.ndarray] | None = None) -> Path:
    """``pruned_argoverse_{CITY}_{ID}_vector_map.xml`` plus the halluc bbox table and its id map."""
    city_id = {"PIT": 10314, "MIA": 10316}[city]
    map_dir.mkdir(parents=True, exist_ok=True)
    lanes = av1_lanes() if lanes is None else lanes
    out = ['<?xml version="1.0" ?>', "<ArgoverseVectorMap>"]
    node = 0
    ways = []
    boxes = []
    for k, lane in enumerate(lanes):
        refs = []
        for x, y in lane:
            out.append(f'  <node id="{node}" x="{x:.6f}" y="{y:.6f}"/>')
            refs.append(node)
            node += 1
        lane_id = 9600000 + k
        way = [f'  <way lane_id="{lane_id}">',
               '    <tag k="has_traffic_control" v="False"/>',
               '    <tag k="turn_direction" v="NONE"/>',
               '    <tag k="is_intersection" v="False"/>',
               f'    <tag k="l_neighbor_id" v="{lane_id + 1 if k + 1 < len(lanes) else "None"}"/>',
               '    <tag k="r_neighbor_id" v="None"/>']
        way += [f'    <nd ref="{r}"/>' for r in refs]
        way += [f'    <tag k="predecessor" v="{lane_id - 1}"/>', f'    <tag k="successor" v="{lane_id + 1}"/>', "  </way>"]
        ways += way
        boxes.append([lane[:, 0].min() - 2, lane[:, 1].min() - 2, lane[:, 0].max() + 2, lane[:, 1].max() + 2])
    out += ways + ["</ArgoverseVectorMap>"]
    path = map_dir / f"pruned_argoverse_{city}_{city_id}_vector_map.xml"
    path.write_text("\n".join(out) + "\n")
    np.save(map_dir / f"{city}_{city_id}_halluc_bbox_table.npy", np.asarray(boxes, dtype=np.float64))
    (map_dir / f"{city}_{city_id}_tableidx_to_laneid_map.json").write_text(
        json.dumps({str(k): 9600000 + k for k in range(len(lanes))})
    )
    return path


def write_av1_dataset(root: Path, split: str = "train", count: int = 3, city: str = "PIT") -> Path:
    """``root/<split>/data/<id>.csv`` (test_obs: 20 steps) and ``root/map_files``."""
    steps = 20 if split == "test_obs" else 50
    for k in range(count):
        write_av1_csv(root / split / "data" / f"{k + 1}.csv", av1_tracks(k), steps, city)
    write_av1_map(root / "map_files", city)
    return root


# ----------------------------------------------------------------------------- Argoverse 2

AV2_TYPES = ("vehicle", "pedestrian", "cyclist", "bus", "static")


def av2_tracks(extra: int = 0) -> list[tuple[Track, int]]:
    """(track, object_category): the AV, a focal vehicle, a scored pedestrian, a partial cyclist, a static
    fragment, then ``extra`` unscored vehicles (benchmarks)."""
    rng = np.random.default_rng(extra)
    more = [(Track(str(2000 + k), "vehicle", (float(rng.uniform(50, 150)), float(rng.uniform(20, 80))),
                   (float(rng.uniform(-10, 10)), float(rng.uniform(-10, 10))), int(rng.integers(0, 30)), int(rng.integers(60, 110))), 1)
            for k in range(extra)]
    return [
        (Track("AV", "vehicle", (100.0, 50.0), (10.0, 0.0)), 1),
        (Track("1001", "vehicle", (110.0, 54.0), (6.0, 2.0)), 3),
        (Track("1002", "pedestrian", (90.0, 60.0), (0.0, 1.2)), 2),
        (Track("1003", "cyclist", (120.0, 40.0), (-3.0, 0.0), 10, 80), 1),
        (Track("1004", "static", (95.0, 45.0), (0.0, 0.0), 0, 4), 0),
    ] + more


def write_av2_scenario(folder: Path, scenario_id: str, test: bool = False, tracks: list[tuple[Track, int]] | None = None,
                       with_map: bool = True, lane_copies: int = 1, city_lanes: int = 0) -> Path:
    """``<folder>/<id>/scenario_<id>.parquet`` (+ ``log_map_archive_<id>.json``) with the release's columns and dtypes.

    ``city_lanes`` > 0 writes ``write_av2_city_map`` of that many lane segments instead of the two test lanes.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    tracks = av2_tracks() if tracks is None else tracks
    steps = 50 if test else 110
    columns: dict[str, list[Any]] = {k: [] for k in (
        "observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
        "heading", "velocity_x", "velocity_y")}
    for track, category in tracks:
        for step in track.steps(steps):
            x, y = track.position(step, 0.1)
            columns["observed"].append(step < 50)
            columns["track_id"].append(track.track_id)
            columns["object_type"].append(track.kind)
            columns["object_category"].append(category)
            columns["timestep"].append(step)
            columns["position_x"].append(x)
            columns["position_y"].append(y)
            columns["heading"].append(track.heading)
            columns["velocity_x"].append(track.velocity[0])
            columns["velocity_y"].append(track.velocity[1])
    rows = len(columns["track_id"])
    start = 315967376959702000
    table = pa.table({
        "observed": pa.array(columns["observed"], pa.bool_()),
        "track_id": pa.array(columns["track_id"], pa.string()),
        "object_type": pa.array(columns["object_type"], pa.string()),
        "object_category": pa.array(columns["object_category"], pa.int64()),
        "timestep": pa.array(columns["timestep"], pa.int64()),
        "position_x": pa.array(columns["position_x"], pa.float64()),
        "position_y": pa.array(columns["position_y"], pa.float64()),
        "heading": pa.array(columns["heading"], pa.float64()),
        "velocity_x": pa.array(columns["velocity_x"], pa.float64()),
        "velocity_y": pa.array(columns["velocity_y"], pa.float64()),
        "scenario_id": pa.array([scenario_id] * rows, pa.string()),
        "start_timestamp": pa.array([start] * rows, pa.int64()),
        "end_timestamp": pa.array([start + 109 * 100_000_000] * rows, pa.int64()),
        "num_timestamps": pa.array([110] * rows, pa.int64()),
        "focal_track_id": pa.array(["1001"] * rows, pa.string()),
        "city": pa.array(["pittsburgh"] * rows, pa.string()),
        "map_id": pa.array([None] * rows, pa.int64()),
        "slice_id": pa.array([None] * rows, pa.string()),
    })
    out = folder / scenario_id
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out / f"scenario_{scenario_id}.parquet")
    if with_map and city_lanes > 0:
        write_av2_city_map(out / f"log_map_archive_{scenario_id}.json", city_lanes, seed=len(tracks))
    elif with_map:
        write_av2_map(out / f"log_map_archive_{scenario_id}.json", lane_copies)
    return out / f"scenario_{scenario_id}.parquet"


def _xyz(points: np.ndarray, z: float = 0.0) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": z} for x, y in points]


def av2_lane_boundaries() -> list[tuple[np.ndarray, np.ndarray]]:
    """(left, right) boundaries: an eastbound lane with unevenly spaced points, and a curved one."""
    left = np.array([[80.0, 52.0], [90.0, 52.0], [130.0, 52.0], [160.0, 52.0]])
    right = np.array([[80.0, 48.0], [150.0, 48.0], [160.0, 48.0]])
    angles = np.linspace(0.0, np.pi / 2, 7)
    left2 = np.stack([100 + 20 * np.cos(angles), 80 + 20 * np.sin(angles)], axis=1)
    right2 = np.stack([100 + 24 * np.cos(angles), 80 + 24 * np.sin(angles)], axis=1)[::2]
    return [(left, right), (left2, right2)]


def write_av2_map(path: Path, copies: int = 1) -> Path:
    """The two lanes of ``av2_lane_boundaries`` (``copies`` > 1 adds shifted copies, for benchmarks)."""
    lanes = {}
    pairs = [(l + [0.0, 6.0 * c], r + [0.0, 6.0 * c]) for c in range(copies) for l, r in av2_lane_boundaries()]
    for k, (left, right) in enumerate(pairs):
        lane_id = 4000 + k
        lanes[str(lane_id)] = {
            "id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
            "left_lane_boundary": _xyz(left, 1.5), "right_lane_boundary": _xyz(right, 1.5),
            "left_lane_mark_type": "SOLID_YELLOW", "right_lane_mark_type": "DASHED_WHITE",
            "left_neighbor_id": None, "right_neighbor_id": None, "predecessors": [], "successors": [lane_id + 1],
        }
    crossing = {"7001": {"edge1": _xyz(np.array([[120.0, 40.0], [120.0, 60.0]])),
                         "edge2": _xyz(np.array([[124.0, 40.0], [124.0, 60.0]])), "id": 7001}}
    area = {"9001": {"area_boundary": _xyz(np.array([[70.0, 40.0], [170.0, 40.0], [170.0, 60.0], [70.0, 60.0]])), "id": 9001}}
    path.write_text(json.dumps({"lane_segments": lanes, "pedestrian_crossings": crossing, "drivable_areas": area}))
    return path


def av2_realistic_tracks(count: int, seed: int = 0) -> list[tuple[Track, int]]:
    """``av2_tracks`` plus unscored agents up to ``count`` tracks, as a real scenario: most tracks partial
    (fragments of 5-40 steps, others entering or leaving), ids as the release's numeric strings."""
    rng = np.random.default_rng(seed)
    kinds = ("vehicle", "vehicle", "vehicle", "pedestrian", "static", "background", "cyclist", "bus", "unknown")
    more = []
    for k in range(max(count - 5, 0)):
        first = int(rng.integers(0, 100))
        last = first + int(rng.integers(5, 40)) if k % 3 == 0 else int(rng.integers(max(first, 50), 110))
        kind = kinds[k % len(kinds)]
        more.append((Track(str(int(rng.integers(1000, 9999)) * 1000 + k), kind,
                           (float(rng.uniform(0, 200)), float(rng.uniform(-50, 150))),
                           (float(rng.uniform(-10, 10)), float(rng.uniform(-10, 10))), first, last), int(k % 4 == 0)))
    return av2_tracks() + more


def _xyz_cm(points: np.ndarray, z: float) -> list[dict[str, float]]:
    """Points as the release writes them: metres to the centimetre."""
    return [{"x": round(float(x), 2), "y": round(float(y), 2), "z": round(z, 2)} for x, y in points]


def _curve(origin: np.ndarray, angle: float, bend: float, offset: float, along: np.ndarray) -> np.ndarray:
    """[P, 2] points ``along`` metres from ``origin`` in direction ``angle``, ``offset`` metres to the left,
    drifting left by ``bend * along**2``."""
    direction = np.array([np.cos(angle), np.sin(angle)])
    normal = np.array([-direction[1], direction[0]])
    return origin + along[:, None] * direction + (offset + bend * along**2)[:, None] * normal


def av2_city_lanes(count: int, seed: int = 0) -> dict[str, Any]:
    """``count`` lane segments laid out as a real AV2 local map: blocks of 2-4 parallel lanes in chains of
    15-40 m segments (gently curved, any orientation, within ~150 m of the scene), neighbours sharing
    their boundary point for point (every other lane storing it reversed), 2-10 points per boundary and
    the release's ``centerline`` (a point every ~2.5 m, z = 0): the point counts of the av2 API's sample
    forecasting map."""
    rng = np.random.default_rng(seed)
    lanes: dict[str, Any] = {}
    lane_id = 40_000_000 + 1000 * seed
    while len(lanes) < count:
        width, ways = 3.5, int(rng.integers(2, 5))
        origin = rng.uniform([-50.0, -100.0], [250.0, 200.0])
        angle, bend = float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-0.01, 0.01))
        along = 0.0
        for _ in range(int(rng.integers(2, 7))):
            length, points = float(rng.uniform(15.0, 40.0)), int(rng.integers(2, 11))
            s = along + np.linspace(0.0, length, points)
            middle = along + np.linspace(0.0, length, int(length / 2.5) + 1)
            along += length
            heights = 12.0 + rng.normal(size=ways + 1)
            ids = [lane_id + k for k in range(ways)]
            for k in range(ways):
                right, left = _curve(origin, angle, bend, width * k, s), _curve(origin, angle, bend, width * (k + 1), s)
                if k % 2:
                    right = right[::-1]
                lanes[str(ids[k])] = {
                    "centerline": _xyz_cm(_curve(origin, angle, bend, width * (k + 0.5), middle), 0.0),
                    "id": ids[k], "is_intersection": bool(rng.random() < 0.2), "lane_type": "VEHICLE",
                    "left_lane_boundary": _xyz_cm(left, float(heights[k + 1])),
                    "right_lane_boundary": _xyz_cm(right, float(heights[k])),
                    "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "SOLID_WHITE",
                    "left_neighbor_id": ids[k + 1] if k + 1 < ways else None,
                    "right_neighbor_id": ids[k - 1] if k else None,
                    "predecessors": [ids[k] - 10] if along > length else [], "successors": [ids[k] + 10]}
            lane_id += 10
        lane_id += 1000
    return dict(list(lanes.items())[:count])


def write_av2_city_map(path: Path, lane_segments: int = 200, crossings: int = 12, areas: int = 8, seed: int = 0) -> Path:
    """A map archive sized and written like a real one (``json.dumps`` with sorted keys, centimetres):
    ``av2_city_lanes``, pedestrian crossings (two 2-point edges each) and drivable areas of 20-200 points."""
    rng = np.random.default_rng(seed + 1)
    crossing = {}
    for k in range(crossings):
        corner = rng.uniform([0.0, -50.0], [200.0, 150.0])
        edge = rng.uniform(3.0, 5.0) * np.array([1.0, 0.0]), rng.uniform(8.0, 20.0) * np.array([0.0, 1.0])
        crossing[str(80_000 + k)] = {"edge1": _xyz_cm(np.array([corner, corner + edge[1]]), 11.0),
                                     "edge2": _xyz_cm(np.array([corner + edge[0], corner + edge[0] + edge[1]]), 11.0),
                                     "id": 80_000 + k}
    area = {}
    for k in range(areas):
        angles = np.sort(rng.uniform(0.0, 2 * np.pi, int(rng.integers(20, 201))))
        radius = rng.uniform(20.0, 80.0) * (1.0 + 0.2 * np.sin(3 * angles))
        center = rng.uniform([0.0, -50.0], [200.0, 150.0])
        outline = center + radius[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        area[str(90_000 + k)] = {"area_boundary": _xyz_cm(outline, 11.5), "id": 90_000 + k}
    path.write_text(json.dumps({"pedestrian_crossings": crossing, "lane_segments": av2_city_lanes(lane_segments, seed),
                                "drivable_areas": area}, sort_keys=True))
    return path


# ----------------------------------------------------------------------------- INTERACTION

INTERACTION_SCENARIO = "DR_USA_Intersection_EP0"


def interaction_tracks(case: int) -> list[Track]:
    offset = 3.0 * case
    return [
        Track("1", "car", (1000.0 + offset, 980.0), (5.0, 0.0)),
        Track("2", "car", (1010.0, 990.0 + offset), (0.0, -4.0), 0, 39),
        Track("3", "pedestrian/bicycle", (1005.0, 1000.0), (1.0, 1.0)),
        Track("4", "car", (1020.0, 985.0), (-3.0, 0.0), 5, 25),  # partial: leaves before the end
    ]


def write_interaction_csv(path: Path, cases: int = 2, test: bool = False, tracks_of=interaction_tracks) -> Path:
    """``case_id,track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width`` (+ test columns)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = "case_id,track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
    if test:
        header += ",track_to_predict,interesting_agent"
    lines = [header]
    frames = 10 if test else 40
    for case in range(1, cases + 1):
        for track in tracks_of(case):
            for step in track.steps(frames):
                x, y = track.position(step, 0.1)
                if track.kind == "car":
                    extra = f"{track.heading!r},4.8,1.9"
                else:
                    extra = ",,"
                line = (f"{float(case)!r},{track.track_id},{step + 1},{(step + 1) * 100},{track.kind},"
                        f"{x:.3f},{y:.3f},{track.velocity[0]:.3f},{track.velocity[1]:.3f},{extra}")
                if test:
                    predict = 1 if track.track_id in ("1", "3") else 0
                    line += f",{predict},{1 if track.track_id == '3' else 0}"
                lines.append(line)
    path.write_text("\n".join(lines) + "\n")
    return path


def interaction_ways() -> dict[int, tuple[str, str | None, np.ndarray]]:
    """way id -> (type, subtype, [P, 2] metres)."""
    xs = np.linspace(960.0, 1060.0, 6)
    return {
        101: ("line_thin", "solid", np.stack([xs, np.full(6, 978.0)], axis=1)),
        102: ("line_thin", "dashed", np.stack([xs, np.full(6, 982.0)], axis=1)),
        103: ("curbstone", "high", np.stack([xs[::-1], np.full(6, 986.0)], axis=1)),  # stored reversed
        104: ("virtual", None, np.array([[1000.0, 960.0], [1000.0, 1040.0]])),
        105: ("pedestrian_marking", None, np.array([[1030.0, 970.0], [1030.0, 995.0]])),
        106: ("traffic_sign", "usR1-1", np.array([[1040.0, 976.0], [1040.5, 976.0]])),
    }


def osm_header(metric: bool) -> list[str]:
    """The release's roots: ``<osm_xy>`` in the metric ``.osm_xy`` files, ``<osm>`` in the lat/lon ``.osm`` ones."""
    root = "osm_xy" if metric else "osm"
    return ["<?xml version='1.0' encoding='UTF-8'?>", f"<{root} version='0.6' upload='false' generator='JOSM'>"]


def osm_footer(metric: bool) -> str:
    return "</osm_xy>" if metric else "</osm>"


def _osm_nodes_and_ways(ways: dict[int, tuple[str, str | None, np.ndarray]], first_node: int, metric: bool,
                        latlon) -> list[str]:
    """The ``<node>`` lines (``x``/``y``, or ``lat``/``lon`` from ``latlon(x, y)``) and then the ``<way>``
    lines (``<nd>`` refs + type / subtype tags) of an INTERACTION OSM file."""
    nodes, way_lines, node = [], [], first_node
    for way_id, (kind, subtype, points) in ways.items():
        refs = []
        for x, y in points:
            if metric:
                nodes.append(f"  <node id='{node}' visible='true' version='1' x='{x:.4f}' y='{y:.4f}' />")
            else:
                lat, lon = latlon(x, y)
                nodes.append(f"  <node id='{node}' visible='true' version='1' lat='{lat:.11f}' lon='{lon:.11f}' />")
            refs.append(node)
            node += 1
        way_lines.append(f"  <way id='{way_id}' visible='true' version='1'>")
        way_lines += [f"    <nd ref='{r}' />" for r in refs]
        way_lines.append(f"    <tag k='type' v='{kind}' />")
        if subtype:
            way_lines.append(f"    <tag k='subtype' v='{subtype}' />")
        way_lines.append("  </way>")
    return nodes + way_lines


def write_interaction_map(path: Path, metric: bool = True) -> Path:
    """Lanelet2 OSM: ``.osm_xy`` (``x``/``y`` attributes) or ``.osm`` (``lat``/``lon``, UTM-31 about (0, 0))."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = osm_header(metric) + _osm_nodes_and_ways(interaction_ways(), 1000, metric, lambda x, y: (y / 110574.0 * 1e-3, x / 111427.0 * 1e-3))
    # (the lat/lon of this map are not used for values; see tests)
    out += [
        "  <relation id='201' visible='true' version='1'>",
        "    <member type='way' ref='102' role='left' />",
        "    <member type='way' ref='101' role='right' />",
        "    <tag k='location' v='urban' />",
        "    <tag k='one_way' v='yes' />",
        "    <tag k='subtype' v='road' />",
        "    <tag k='type' v='lanelet' />",
        "  </relation>",
        "  <relation id='202' visible='true' version='1'>",
        "    <member type='way' ref='103' role='left' />",
        "    <member type='way' ref='102' role='right' />",
        "    <tag k='subtype' v='road' />",
        "    <tag k='type' v='lanelet' />",
        "  </relation>",
        osm_footer(metric),
    ]
    path.write_text("\n".join(out) + "\n")
    return path


def write_lanelet_osm(path: Path, ways: dict[int, tuple[str, str | None, np.ndarray]],
                      lanelets: dict[int, tuple[int, int]], metric: bool = False, latlon=None) -> Path:
    """Lanelet2 OSM as INTERACTION ships it: ``<node>`` with ``lat``/``lon`` (``.osm``, about the origin
    (0, 0)) or ``x``/``y`` (``.osm_xy``), ``<way>`` = ``<nd>`` refs + type / subtype tags, and a
    ``type=lanelet`` relation per lanelet id -> (left way id, right way id). ``ways``: way id -> (type,
    subtype, [P, 2] metres, in the order the way's nodes are stored)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # near (0, 0): about 110574 m per degree of latitude, 111320 m per degree of longitude
    out = osm_header(metric) + _osm_nodes_and_ways(ways, 5000, metric, latlon or (lambda x, y: (y / 110574.0, x / 111320.0)))
    for relation_id, (left, right) in lanelets.items():
        out += [
            f"  <relation id='{relation_id}' visible='true' version='1'>",
            f"    <member type='way' ref='{left}' role='left' />",
            f"    <member type='way' ref='{right}' role='right' />",
            "    <tag k='location' v='urban' />",
            "    <tag k='subtype' v='road' />",
            "    <tag k='type' v='lanelet' />",
            "  </relation>",
        ]
    out.append(osm_footer(metric))
    path.write_text("\n".join(out) + "\n")
    return path


def local_to_latlon(x: float, y: float) -> tuple[float, float]:
    """The lat/lon (degrees) whose UTM projection about (0, 0) is (x, y) metres, by Newton's method on
    the reader's forward projection: what the release's ``.osm`` holds for an ``.osm_xy`` node."""
    from rmp.data.readers.interaction import latlon_to_local

    lat, lon = y / 110574.0, x / 111320.0
    for _ in range(8):
        base = latlon_to_local(np.array([lat]), np.array([lon]))[0]
        eps = 1e-7
        d_lat = (latlon_to_local(np.array([lat + eps]), np.array([lon]))[0] - base) / eps
        d_lon = (latlon_to_local(np.array([lat]), np.array([lon + eps]))[0] - base) / eps
        step = np.linalg.solve(np.stack([d_lat, d_lon], axis=1), np.array([x, y]) - base)
        lat, lon = lat + step[0], lon + step[1]
    return float(lat), float(lon)


def write_interaction_map_pair(maps: Path, scenario: str, offset: float = 0.0) -> tuple[Path, Path]:
    """Both map files of one scenario, as the release ships them: ``<scenario>.osm_xy`` (root
    ``<osm_xy>``, metric x/y) and ``<scenario>.osm`` (root ``<osm>``, lat/lon of the same nodes, with
    the same ids). ``offset`` (m) shifts the ``.osm``'s nodes east, for a pair that disagrees."""
    ways, lanelets = interaction_two_way_ways(), INTERACTION_TWO_WAY_LANELETS
    metric = write_lanelet_osm(maps / f"{scenario}.osm_xy", ways, lanelets, metric=True)
    geographic = write_lanelet_osm(maps / f"{scenario}.osm", ways, lanelets, metric=False,
                                   latlon=lambda x, y: local_to_latlon(x + offset, y))
    return metric, geographic


def interaction_two_way_ways() -> dict[int, tuple[str, str | None, np.ndarray]]:
    """A two-way road along x (south kerb y=996, shared centre line y=1000, north kerb y=1004, all
    stored west -> east) and, to the north, a one-way road (bounds y=1020 and y=1024) whose two
    ways are both stored east -> west."""
    xs = np.linspace(960.0, 1060.0, 6)

    def line(y: float, reverse: bool = False) -> np.ndarray:
        points = np.stack([xs, np.full(6, y)], axis=1)
        return points[::-1] if reverse else points

    return {
        311: ("curbstone", "high", line(996.0)),
        312: ("line_thin", "dashed", line(1000.0)),  # the centre line, stored once for both directions
        313: ("curbstone", "high", line(1004.0)),
        321: ("line_thin", "solid", line(1020.0, reverse=True)),
        322: ("line_thin", "solid", line(1024.0, reverse=True)),
    }


# lanelet id -> (left way, right way). 401: eastbound (its left bound, the centre line, is to the north);
# 402: westbound (its left bound, the same centre line, is to the south); 403: eastbound, both ways reversed
INTERACTION_TWO_WAY_LANELETS = {401: (312, 311), 402: (312, 313), 403: (322, 321)}


def write_interaction_two_way_map(path: Path, metric: bool = False) -> Path:
    return write_lanelet_osm(path, interaction_two_way_ways(), INTERACTION_TWO_WAY_LANELETS, metric)


def interaction_ego_tracks(case: int) -> list[Track]:
    """Test-split tracks: cars 11, 12, 14 to predict, car 13 the interesting agent (ego), car 15 context."""
    return [
        Track("11", "car", (1000.0, 998.0), (5.0, 0.0)),
        Track("12", "car", (1040.0, 1002.0), (-5.0, 0.0)),
        Track("13", "car", (990.0, 998.0), (6.0, 0.0)),
        Track("14", "car", (1010.0, 1002.0), (-4.0, 0.0)),
        Track("15", "car", (1030.0, 998.0), (0.0, 0.0)),
    ]


def write_interaction_test_csv(path: Path, cases: int = 1, tracks_of=interaction_ego_tracks,
                               to_predict: tuple[str, ...] = ("11", "12", "13", "14"),
                               interesting: tuple[str, ...] = ("13",)) -> Path:
    """A test ``_obs`` file: 10 frames, ``...,width,track_to_predict,interesting_agent`` (flags per track)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["case_id,track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width,"
             "track_to_predict,interesting_agent"]
    for case in range(1, cases + 1):
        for track in tracks_of(case):
            for step in track.steps(10):
                x, y = track.position(step, 0.1)
                extra = f"{track.heading!r},4.8,1.9" if track.kind == "car" else ",,"
                lines.append(f"{float(case)!r},{track.track_id},{step + 1},{(step + 1) * 100},{track.kind},"
                             f"{x:.3f},{y:.3f},{track.velocity[0]:.3f},{track.velocity[1]:.3f},{extra},"
                             f"{int(track.track_id in to_predict)},{int(track.track_id in interesting)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_interaction_dataset(root: Path, split: str = "train", cases: int = 2, scenario: str = INTERACTION_SCENARIO) -> Path:
    name = {"train": f"train/{scenario}_train.csv", "val": f"val/{scenario}_val.csv",
            "test": f"test_multi-agent/{scenario}_obs.csv"}[split]
    write_interaction_csv(root / name, cases, test=split == "test")
    write_interaction_map(root / "maps" / f"{scenario}.osm_xy")
    return root / name


# ----------------------------------------------------------------------------- nuScenes

NUSC_VERSION = "v1.0-mini"
NUSC_SAMPLES = 20


def _token(prefix: str, *parts: int) -> str:
    body = prefix + "".join(f"{p:04d}" for p in parts)
    return (body + "0" * 32)[:32]


def nuscenes_tracks() -> list[tuple[Track, str]]:
    """(track at 2 Hz, category name); steps are sample indices of the one scene."""
    return [
        (Track("a", "car", (400.0, 1100.0), (4.0, 2.0)), "vehicle.car"),
        (Track("b", "ped", (410.0, 1110.0), (0.0, 1.0), 3, 15), "human.pedestrian.adult"),
        (Track("c", "bike", (390.0, 1090.0), (2.0, 0.0), 0, 19), "vehicle.bicycle"),
        (Track("d", "cone", (405.0, 1095.0), (0.0, 0.0)), "movable_object.trafficcone"),
    ]


def _quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def nuscenes_ego_pose(sample: int) -> tuple[float, float, float]:
    """The recording vehicle's (x, y, yaw) at a sample of the fixture scene: it speeds up and turns left."""
    return 395.0 + 2.5 * sample + 0.05 * sample**2, 1098.0 + 0.1 * sample, 0.02 * sample


def _nuscenes_ego_tables(tables: Path, samples: list[str], timestamps: list[int]) -> None:
    """``sensor``, ``calibrated_sensor``, ``sample_data`` and ``ego_pose`` as the real tables lay them out:
    a record per sweep and image, keyframes and sweeps interleaved, a pose per record; only the
    ``LIDAR_TOP`` keyframes carry the ego pose of a sample (the camera's and the sweeps' are elsewhere)."""
    sensors = [{"token": _token("sensor", k), "channel": channel, "modality": modality}
               for k, (channel, modality) in enumerate((("CAM_FRONT", "camera"), ("LIDAR_TOP", "lidar"), ("RADAR_FRONT", "radar")))]
    calibrated = [{"token": _token("calib", k), "sensor_token": sensor["token"], "translation": [0.9, 0.0, 1.8],
                   "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []} for k, sensor in enumerate(sensors)]
    data, poses = [], []
    for i, (sample, stamp) in enumerate(zip(samples, timestamps)):
        for k, (sensor, key, offset) in enumerate(((0, True, 0.1), (1, False, -0.05), (1, True, 0.0), (2, True, 0.07))):
            pose = _token("pose", i, k)
            x, y, yaw = nuscenes_ego_pose(i)
            shift = 0.0 if (sensor, key) == (1, True) else 30.0 + k  # another sensor's moment: another place
            poses.append({"token": pose, "timestamp": stamp + int(offset * 1e6), "rotation": _quaternion(yaw + shift / 100),
                          "translation": [x + shift, y - shift, 0.0]})
            channel = sensors[sensor]["channel"]
            data.append({"token": _token("sd", i, k), "sample_token": sample, "ego_pose_token": pose,
                         "calibrated_sensor_token": calibrated[sensor]["token"], "timestamp": stamp + int(offset * 1e6),
                         "fileformat": "pcd" if sensor else "jpg", "is_key_frame": key, "height": 0, "width": 0,
                         "filename": f"{'samples' if key else 'sweeps'}/{channel}/n008__{channel}__{stamp}.pcd.bin",
                         "prev": "", "next": ""})
    for name, rows in (("sensor", sensors), ("calibrated_sensor", calibrated), ("sample_data", data), ("ego_pose", poses)):
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=0))


def write_nuscenes(root: Path, location: str = "singapore-onenorth", with_map: bool = True,
                   scene_name: str = "scene-0103", with_ego: bool = True) -> dict[str, Any]:
    """``<root>/v1.0-mini/*.json``, ``maps/prediction/prediction_scenes.json``, ``maps/expansion/<location>.json``;
    ``with_ego``: the sensor tables with the ego poses too.

    Returns the tokens the tests need: ``instances`` (track id -> token), ``samples`` (list).
    """
    tables = root / NUSC_VERSION
    tables.mkdir(parents=True, exist_ok=True)
    log = {"token": _token("log"), "logfile": "n008-2018-08-01", "vehicle": "n008", "date_captured": "2018-08-01",
           "location": location}
    scene_token = _token("scene")
    samples = [_token("sample", i) for i in range(NUSC_SAMPLES)]
    sample_rows = [{"token": samples[i], "timestamp": 1533151603547590 + i * 500_000,
                    "prev": samples[i - 1] if i else "", "next": samples[i + 1] if i + 1 < NUSC_SAMPLES else "",
                    "scene_token": scene_token} for i in range(NUSC_SAMPLES)]
    scene = {"token": scene_token, "log_token": log["token"], "nbr_samples": NUSC_SAMPLES,
             "first_sample_token": samples[0], "last_sample_token": samples[-1], "name": scene_name,
             "description": "synthetic"}
    categories, instances, annotations = [], [], []
    instance_tokens: dict[str, str] = {}
    for k, (track, category) in enumerate(nuscenes_tracks()):
        cat_token = _token("cat", k)
        categories.append({"token": cat_token, "name": category, "description": category, "index": k})
        inst = _token("inst", k)
        instance_tokens[track.track_id] = inst
        steps = list(track.steps(NUSC_SAMPLES))
        tokens = [_token("ann", k, s) for s in steps]
        for j, s in enumerate(steps):
            x, y = track.position(s, 0.5)
            annotations.append({
                "token": tokens[j], "sample_token": samples[s], "instance_token": inst, "visibility_token": "4",
                "attribute_tokens": [], "translation": [x, y, 1.0], "size": [1.9, 4.6, 1.7] if track.kind == "car" else [0.7, 0.8, 1.7],
                "rotation": _quaternion(track.heading if track.kind != "cone" else 0.3),
                "prev": tokens[j - 1] if j else "", "next": tokens[j + 1] if j + 1 < len(tokens) else "",
                "num_lidar_pts": 10, "num_radar_pts": 0,
            })
        instances.append({"token": inst, "category_token": cat_token, "nbr_annotations": len(tokens),
                          "first_annotation_token": tokens[0], "last_annotation_token": tokens[-1]})
    for name, rows in (("log", [log]), ("scene", [scene]), ("sample", sample_rows), ("category", categories),
                       ("instance", instances), ("sample_annotation", annotations),
                       ("map", [{"token": _token("map"), "log_tokens": [log["token"]], "category": "semantic_prior",
                                 "filename": "maps/53992ee3023e5494b90c316c183be829.png"}])):
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=0))
    if with_ego:
        _nuscenes_ego_tables(tables, samples, [row["timestamp"] for row in sample_rows])
    pred = root / "maps" / "prediction"
    pred.mkdir(parents=True, exist_ok=True)
    pairs = [f"{instance_tokens['a']}_{samples[6]}", f"{instance_tokens['b']}_{samples[8]}", f"{instance_tokens['a']}_{samples[10]}"]
    (pred / "prediction_scenes.json").write_text(json.dumps({scene_name: pairs, "scene-9999": ["x_y"]}))
    if with_map:
        write_nuscenes_map(root / "maps" / "expansion" / f"{location}.json")
    return {"instances": instance_tokens, "samples": samples, "pairs": pairs}


def write_nuscenes_map(path: Path) -> Path:
    """Map expansion JSON: nodes, lines, polygons, one lane with a straight arcline path, dividers, a crossing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    nodes, lines, polygons = [], [], []

    def add_nodes(points: list[tuple[float, float]]) -> list[str]:
        tokens = []
        for x, y in points:
            token = _token("node", len(nodes))
            nodes.append({"token": token, "x": x, "y": y})
            tokens.append(token)
        return tokens

    lane_poly = {"token": _token("poly", 0), "exterior_node_tokens": add_nodes([(380, 1098), (440, 1098), (440, 1102), (380, 1102)]), "holes": []}
    cross_poly = {"token": _token("poly", 1), "exterior_node_tokens": add_nodes([(415, 1090), (419, 1090), (419, 1115), (415, 1115)]), "holes": []}
    area_poly = {"token": _token("poly", 2), "exterior_node_tokens": add_nodes([(370, 1080), (450, 1080), (450, 1120), (370, 1120)]), "holes": []}
    polygons += [lane_poly, cross_poly, area_poly]
    divider_line = {"token": _token("line", 0), "node_tokens": add_nodes([(380, 1102), (440, 1102)])}
    road_line = {"token": _token("line", 1), "node_tokens": add_nodes([(380, 1106), (440, 1106)])}
    lines += [divider_line, road_line]
    lane_token = _token("lane", 0)
    payload = {
        "version": "1.3", "node": nodes, "line": lines, "polygon": polygons,
        "drivable_area": [{"token": _token("da", 0), "polygon_tokens": [area_poly["token"]]}],
        "road_segment": [], "road_block": [],
        "lane": [{"token": lane_token, "polygon_token": lane_poly["token"], "lane_type": "CAR",
                  "from_edge_line_token": "", "to_edge_line_token": "", "left_lane_divider_segments": [],
                  "right_lane_divider_segments": []}],
        "lane_connector": [],
        "ped_crossing": [{"token": _token("ped", 0), "polygon_token": cross_poly["token"], "road_segment_token": ""}],
        "walkway": [], "stop_line": [], "carpark_area": [],
        "road_divider": [{"token": _token("rd", 0), "line_token": road_line["token"], "road_segment_token": ""}],
        "lane_divider": [{"token": _token("ld", 0), "line_token": divider_line["token"], "lane_divider_segments": []}],
        "traffic_light": [], "canvas_edge": {}, "connectivity": {lane_token: {"incoming": [], "outgoing": []}},
        "arcline_path_3": {lane_token: [
            {"start_pose": [380.0, 1100.0, 0.0], "end_pose": [420.0, 1100.0, 0.0], "shape": "LSR",
             "radius": 999.0, "segment_length": [0.0, 40.0, 0.0]},
            {"start_pose": [420.0, 1100.0, 0.0], "end_pose": [430.0, 1110.0, math.pi / 2], "shape": "LSR",
             "radius": 10.0, "segment_length": [10.0 * math.pi / 2, 0.0, 0.0]},
        ]},
    }
    path.write_text(json.dumps(payload))
    return path


# ----------------------------------------------------------------------------- ScenarioNet


def scenarionet_scenario(scenario_id: str = "sd_waymo_v1.2_abc", steps: int = 91, current: int = 10) -> dict[str, Any]:
    """A MetaDrive scenario description dict (numpy arrays as the converters write them)."""
    tracks = {}
    spec = [("ego", "VEHICLE", (0.0, 0.0), (10.0, 0.0), 0, steps - 1),
            ("201", "VEHICLE", (20.0, 3.5), (8.0, 0.5), 0, steps - 1),
            ("202", "PEDESTRIAN", (15.0, -8.0), (0.0, 1.3), 5, 60),
            ("203", "TRAFFIC_CONE", (30.0, 0.0), (0.0, 0.0), 0, steps - 1)]
    for track_id, kind, start, vel, first, last in spec:
        t = np.arange(steps)
        position = np.zeros((steps, 3))
        position[:, 0] = start[0] + vel[0] * t * 0.1
        position[:, 1] = start[1] + vel[1] * t * 0.1
        valid = (t >= first) & (t <= last)
        position[~valid] = 0.0
        heading = np.where(valid, math.atan2(vel[1], vel[0]), 0.0)
        velocity = np.where(valid[:, None], np.array(vel)[None], 0.0)
        tracks[track_id] = {"type": kind, "state": {
            "position": position.astype(np.float32), "heading": heading.astype(np.float32),
            "velocity": velocity.astype(np.float32), "valid": valid,
            "length": np.full((steps, 1), 4.5 if kind == "VEHICLE" else 0.6, np.float32),
            "width": np.full((steps, 1), 2.0 if kind == "VEHICLE" else 0.6, np.float32),
            "height": np.full((steps, 1), 1.5, np.float32)}, "metadata": {"track_length": steps, "type": kind,
                                                                       "object_id": track_id, "dataset": "waymo"}}
    xs = np.linspace(-20.0, 80.0, 101)
    map_features = {
        "100": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([xs, np.zeros(101), np.zeros(101)], axis=1),
                "entry_lanes": [], "exit_lanes": [], "left_neighbor": [], "right_neighbor": []},
        "101": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.stack([xs, np.full(101, 1.75)], axis=1)},
        "102": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.stack([xs, np.full(101, -1.75), np.zeros(101)], axis=1)},
        "103": {"type": "CROSSWALK", "polygon": np.array([[40.0, -5.0], [44.0, -5.0], [44.0, 5.0], [40.0, 5.0]])},
        "104": {"type": "STOP_SIGN", "position": np.array([50.0, 2.0, 0.0]), "lane": ["100"]},
        "105": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([xs + 2000.0, np.zeros(101), np.zeros(101)], axis=1)},
    }
    metadata = {"id": scenario_id, "dataset": "waymo", "map": "waymo", "sample_rate": 0.1,
                "ts": np.arange(steps) * 0.1, "sdc_id": "ego", "current_time_index": current,
                "tracks_to_predict": {"201": {"track_index": 1, "track_id": "201", "difficulty": 0, "object_type": "VEHICLE"},
                                      "202": {"track_index": 2, "track_id": "202", "difficulty": 0, "object_type": "PEDESTRIAN"}},
                "object_summary": {}, "number_summary": {}, "scenario_id": scenario_id}
    return {"id": scenario_id, "version": "2024-01", "length": steps, "metadata": metadata, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": map_features}


def write_scenarionet(root: Path, count: int = 2, subfolder: str = "part_0") -> list[str]:
    """``dataset_summary.pkl``, ``dataset_mapping.pkl`` and ``<subfolder>/sd_*.pkl``."""
    (root / subfolder).mkdir(parents=True, exist_ok=True)
    summary, mapping, names = {}, {}, []
    for k in range(count):
        scenario = scenarionet_scenario(f"scenario_{k}")
        name = f"sd_waymo_v1.2_scenario_{k}.pkl"
        with open(root / subfolder / name, "wb") as handle:
            pickle.dump(scenario, handle)
        summary[name] = scenario["metadata"]
        mapping[name] = subfolder
        names.append(name)
    with open(root / "dataset_summary.pkl", "wb") as handle:
        pickle.dump(summary, handle)
    with open(root / "dataset_mapping.pkl", "wb") as handle:
        pickle.dump(mapping, handle)
    return names


# ScenarioNet's nuScenes conversion, as real files have it: keyframes at 2 Hz interpolated to 10 Hz,
# the past cut at the start of a scene (81, 76, 71 or 66 steps) while the future is always 6 s, no
# current_time_index, tracks_to_predict naming the challenge's instance (the sample's agent, not the
# ego), velocity = forward difference (p[t+1] - p[t]) / 0.1 s,
# the ego's size swapped (1.73 m long, 4.08 m wide), drivable-area outlines stored as road lines named
# boundary_N, walkways as polygon-only ROAD_EDGE_SIDEWALK features, lanes with a polygon beside the
# centreline, and ids of 76 characters.
NUSC_SNET_ID = "scene-0103_" + "ca9a282c9e77460f8360f564131a8af5" + "_" + "0" * 32  # 76 characters


def _interpolated(keyframes: np.ndarray, key_valid: np.ndarray, per_key: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe values [K, D] -> 10 Hz values [(K - 1) * 5 + 1, D] linearly between valid keyframe pairs."""
    count = (len(keyframes) - 1) * per_key + 1
    values = np.zeros((count, keyframes.shape[1]))
    valid = np.zeros(count, dtype=bool)
    for k in range(len(keyframes)):
        if not key_valid[k]:
            continue
        valid[k * per_key] = True
        values[k * per_key] = keyframes[k]
        if k + 1 < len(keyframes) and key_valid[k + 1]:
            for j in range(1, per_key):
                values[k * per_key + j] = keyframes[k] + (keyframes[k + 1] - keyframes[k]) * j / per_key
                valid[k * per_key + j] = True
    return values, valid


def scenarionet_nuscenes_scenario(past_keyframes: int = 4, agents: int = 6, lanes: int = 8, seed: int = 0,
                                  scenario_id: str = NUSC_SNET_ID, instance: str | None = "a1b2") -> dict[str, Any]:
    """A ScenarioNet nuScenes prediction scenario with ``past_keyframes`` (1..4) before the current one;
    ``instance``: the challenge's agent of the sample, named in ``tracks_to_predict`` (None: none named).

    Agents: the ego (accelerating, always valid), an accelerating car, a pedestrian that turns, a car
    that appears at the current keyframe, then ``agents - 4`` more cars; keyframe positions follow
    known curves, so forward and backward differences differ.
    """
    rng = np.random.default_rng(seed)
    keys = past_keyframes + 1 + 12
    current_key = past_keyframes
    times = (np.arange(keys) - current_key) * 0.5  # s, 0 at the current keyframe
    def accelerating(start, direction, speed, accel):
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        s = speed * (times + 2.0) + 0.5 * accel * (times + 2.0) ** 2
        return np.asarray(start, float)[None] + s[:, None] * d[None]
    specs = [
        ("ego", "VEHICLE", accelerating((0.0, 0.0), (1.0, 0.0), 4.0, 1.0), np.ones(keys, bool), (1.73, 4.08)),
        ("a1b2", "VEHICLE", accelerating((10.0, 3.5), (1.0, 0.1), 6.0, 0.8), np.ones(keys, bool), (4.6, 1.9)),
        ("c3d4", "PEDESTRIAN", np.stack([5.0 + 1.2 * np.cos(times * 0.3) * times, -6.0 + 1.2 * np.sin(times * 0.3 + 1.0) * times], 1),
         np.ones(keys, bool), (0.7, 0.7)),
        ("e5f6", "VEHICLE", accelerating((30.0, -3.5), (-1.0, 0.0), 5.0, -0.5), np.arange(keys) >= current_key, (4.4, 1.8)),
    ]
    for k in range(max(agents - 4, 0)):
        start = (float(rng.uniform(-40, 60)), float(rng.uniform(-30, 30)))
        angle = float(rng.uniform(-np.pi, np.pi))
        specs.append((f"{k:04x}" * 8, "VEHICLE", accelerating(start, (np.cos(angle), np.sin(angle)), float(rng.uniform(0, 10)),
                                                             float(rng.uniform(-1, 1))), np.ones(keys, bool), (4.5, 1.9)))
    tracks = {}
    for track_id, kind, key_xy, key_valid, (length, width) in specs:
        key_heading = np.arctan2(np.gradient(key_xy[:, 1]), np.gradient(key_xy[:, 0]))
        key_block = np.concatenate([key_xy, np.zeros((keys, 1)), np.unwrap(key_heading)[:, None]], axis=1)
        block, valid = _interpolated(key_block, key_valid)
        position = block[:, :3]
        velocity = np.zeros((len(block), 2))
        velocity[:-1] = (position[1:, :2] - position[:-1, :2]) / 0.1  # the converter's forward difference
        for t in range(1, len(valid)):
            if not valid[t]:
                velocity[t] = velocity[t - 1] = 0.0
        velocity[-1] = 0.0
        steps = len(block)
        tracks[track_id] = {"type": kind, "state": {
            "position": np.where(valid[:, None], position, 0.0), "heading": np.where(valid, block[:, 3], 0.0),
            "velocity": np.where(valid[:, None], velocity, 0.0), "valid": valid.astype(np.float64),
            "length": np.where(valid, length, 0.0)[:, None], "width": np.where(valid, width, 0.0)[:, None],
            "height": np.where(valid, 1.6, 0.0)[:, None]},
            "metadata": {"track_length": steps, "type": kind, "object_id": track_id, "original_id": track_id}}
    steps = (keys - 1) * 5 + 1
    map_features: dict[str, Any] = {}
    for k in range(lanes):
        y = -10.5 + 3.5 * (k % 6)
        xs = np.arange(-60.0 + 200 * (k // 6), 80.0 + 200 * (k // 6), 1.0)
        center = np.stack([xs, np.full(len(xs), y), np.zeros(len(xs))], axis=1)
        polygon = np.array([[xs[0], y - 1.75], [xs[-1], y - 1.75], [xs[-1], y + 1.75], [xs[0], y + 1.75], [xs[0], y - 1.75]])
        map_features[f"lane-{k:04d}-" + "f" * 28] = {
            "type": "LANE_SURFACE_STREET", "polyline": center, "polygon": polygon, "entry_lanes": [], "exit_lanes": [],
            "left_neighbor": [], "right_neighbor": []}
        map_features[f"divider-{k:04d}"] = {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                                             "polyline": np.stack([xs, np.full(len(xs), y + 1.75)], axis=1)}
    map_features["boundary_0"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.array(
        [[-60.0, -12.25], [80.0, -12.25], [80.0, 12.25], [-60.0, 12.25], [-60.0, -12.25]])}
    map_features["walkway-0001"] = {"type": "ROAD_EDGE_SIDEWALK", "polygon": np.array(
        [[-60.0, 12.5], [80.0, 12.5], [80.0, 16.0], [-60.0, 16.0]])}
    map_features["crossing-0001"] = {"type": "CROSSWALK", "polygon": np.array([[40.0, -12.0], [44.0, -12.0], [44.0, 12.0], [40.0, 12.0]])}
    map_features["connector-0001"] = {"type": "LANE_SURFACE_UNSTRUCTURE", "polyline": np.stack(
        [np.linspace(80.0, 100.0, 21), np.linspace(0.0, 20.0, 21), np.zeros(21)], axis=1), "entry_lanes": [], "exit_lanes": []}
    metadata = {"dataset": "nuscenes", "map": "singapore-onenorth", "date": "2018-08-01", "coordinate": "right-handed",
                "id": scenario_id.split("_")[0], "scenario_id": scenario_id.split("_")[0], "sample_rate": 0.1,
                "ts": np.arange(0.0, (keys - 1) * 0.5 + 0.1, 0.1)[:steps], "sdc_id": "ego", "metadrive_processed": False,
                "number_summary": {}, "object_summary": {}}
    if instance is not None:
        metadata["tracks_to_predict"] = {instance: {"track_index": list(tracks).index(instance), "track_id": instance,
                                                    "difficulty": 0, "object_type": tracks[instance]["type"]}}
    return {"id": scenario_id, "version": "nuscenesv1.0-trainval", "length": steps, "metadata": metadata,
            "tracks": tracks, "dynamic_map_states": {}, "map_features": map_features}


def write_scenarionet_nuscenes(root: Path, pasts: tuple[int, ...] = (4, 3, 2, 1), subfolder: str = "nuscenes_0",
                               **options: Any) -> list[str]:
    """A ScenarioNet folder of nuScenes scenarios with the given past keyframes (81, 76, 71, 66 steps)."""
    (root / subfolder).mkdir(parents=True, exist_ok=True)
    summary, mapping, names = {}, {}, []
    for k, past in enumerate(pasts):
        scenario_id = f"scene-{100 + k // 2:04d}" + NUSC_SNET_ID[10:-3] + f"{k:03d}"  # two samples per scene
        scenario = scenarionet_nuscenes_scenario(past, seed=k, scenario_id=scenario_id, **options)
        name = f"sd_nuscenes_v1.0-trainval_{scenario_id}.pkl"
        with open(root / subfolder / name, "wb") as handle:
            pickle.dump(scenario, handle)
        summary[name] = scenario["metadata"]
        mapping[name] = subfolder
        names.append(name)
    with open(root / "dataset_summary.pkl", "wb") as handle:
        pickle.dump(summary, handle)
    with open(root / "dataset_mapping.pkl", "wb") as handle:
        pickle.dump(mapping, handle)
    return names


def scenarionet_nuscenes_scene(keyframes: int = 40, scene: str = "scene-0103", seed: int = 0) -> dict[str, Any]:
    """A ScenarioNet nuScenes conversion in *scene mode* (``convert_nuscenes --split v1.0-*``, the
    converter's default, ``prediction=False``): the whole scene's keyframes interpolated to 10 Hz,
    ``(keyframes - 1) * 5 + 1`` steps (196 for a 20 s scene of 40 keyframes); ``id``, ``metadata.id``
    and ``metadata.scenario_id`` the scene's name; ``version`` "nuscenes" + the table version; as in
    prediction mode no ``current_time_index`` and no ``tracks_to_predict``."""
    data = scenarionet_nuscenes_scenario(keyframes - 13, seed=seed, scenario_id=scene)
    data["version"] = "nuscenesv1.0-trainval"
    return data


# Argoverse 2 with a real map's layout: blocks of parallel lanes that share their boundaries (lane k's
# left boundary is lane k+1's right one, stored in the opposite direction every other lane), chained
# in 30 m segments; the focal agent near one block and a crowd of unscored agents near another.
def av2_block_lanes(origin: tuple[float, float], lanes: int = 4, segments: int = 6, width: float = 3.5,
                    first_id: int = 5000) -> dict[str, Any]:
    out = {}
    for k in range(lanes):
        for j in range(segments):
            xs = origin[0] + 30.0 * j + np.linspace(0.0, 30.0, 11)
            right = np.stack([xs, np.full(11, origin[1] + width * k)], axis=1)
            left = np.stack([xs, np.full(11, origin[1] + width * (k + 1))], axis=1)
            if k % 2:  # the shared boundary written the other way round by the neighbour
                right = right[::-1]
            lane_id = first_id + 100 * k + j
            out[str(lane_id)] = {
                "id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
                "left_lane_boundary": _xyz(left, 0.5), "right_lane_boundary": _xyz(right, 0.5),
                "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "DASHED_WHITE",
                "left_neighbor_id": lane_id + 100 if k + 1 < lanes else None,
                "right_neighbor_id": lane_id - 100 if k else None,
                "predecessors": [lane_id - 1] if j else [], "successors": [lane_id + 1] if j + 1 < segments else []}
    return out


def write_av2_crowded_scenario(folder: Path, scenario_id: str = "crowd", crowd: int = 50) -> Path:
    """Focal agent and AV at x ~ 0 on their own block of lanes; ``crowd`` unscored agents 150-300 m
    away on a bigger block. Returns the parquet path."""
    rng = np.random.default_rng(3)
    tracks = [(Track("AV", "vehicle", (-5.0, 1.75), (8.0, 0.0)), 1), (Track("1001", "vehicle", (0.0, 5.25), (6.0, 0.0)), 3)]
    tracks += [(Track(str(3000 + k), "vehicle", (float(rng.uniform(150, 300)), float(rng.uniform(0, 14))),
                      (float(rng.uniform(-5, 5)), 0.0)), 1) for k in range(crowd)]
    path = write_av2_scenario(folder, scenario_id, tracks=tracks, with_map=False)
    lanes = av2_block_lanes((-60.0, 0.0), lanes=4, segments=4, first_id=5000)
    lanes.update(av2_block_lanes((140.0, 0.0), lanes=4, segments=8, first_id=7000))
    area = {"9001": {"area_boundary": _xyz(np.array([[-60.0, 0.0], [380.0, 0.0], [380.0, 14.0], [-60.0, 14.0]])), "id": 9001}}
    (path.parent / f"log_map_archive_{scenario_id}.json").write_text(
        json.dumps({"lane_segments": lanes, "pedestrian_crossings": {}, "drivable_areas": area}))
    return path


# ScenarioNet databases as ScenarioNet writes them: ``write_to_directory`` leaves one folder per worker
# (``<name>_<i>``, its scenario pickles beside its own summary and mapping ``{file: ""}``) and, at the
# top, the summary and the mapping that ``merge_database`` builds: ``{file: relpath(<worker folder>,
# <database>)}``; the summary is the scenarios' metadata with arrays turned into lists
# (``dict_recursive_remove_array_and_set``). ``merge_database`` of whole databases does the same, so a
# merged database's entries read ``../A/A_0``.


def _summary_entry(value: Any) -> Any:
    """ScenarioNet's ``dict_recursive_remove_array_and_set``: arrays -> lists, sets -> tuples."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, set):
        return tuple(value)
    if isinstance(value, dict):
        return {k: _summary_entry(v) for k, v in value.items()}
    return value


def _save_index(folder: Path, summary: dict[str, Any], mapping: dict[str, str]) -> None:
    with open(folder / "dataset_summary.pkl", "wb") as handle:
        pickle.dump(_summary_entry(summary), handle)
    with open(folder / "dataset_mapping.pkl", "wb") as handle:
        pickle.dump(mapping, handle)


def write_scenarionet_database(database: Path, scenarios: list[dict[str, Any]], dataset: str = "waymo",
                               version: str = "v1.2") -> list[str]:
    """A database as ``write_to_directory`` (one worker) leaves it; returns the scenario file names."""
    worker = database / f"{database.name}_0"
    worker.mkdir(parents=True, exist_ok=True)
    summary, mapping = {}, {}
    for scenario in scenarios:
        name = f"sd_{dataset}_{version}_{scenario['id']}.pkl"  # SD.get_export_file_name
        with open(worker / name, "wb") as handle:
            pickle.dump(scenario, handle)
        summary[name] = scenario["metadata"]
        mapping[name] = ""
    _save_index(worker, summary, mapping)
    merge_scenarionet(database, worker)
    return list(summary)


def merge_scenarionet(output: Path, *databases: Path) -> dict[str, str]:
    """ScenarioNet's ``merge_database(output, *databases)``: the merged summary and relative mapping."""
    output_abs = os.path.abspath(output)
    os.makedirs(output_abs, exist_ok=True)
    summaries, mappings = {}, {}
    for database in databases:
        source = os.path.abspath(database)
        with open(os.path.join(source, "dataset_summary.pkl"), "rb") as handle:
            summaries.update(pickle.load(handle))
        with open(os.path.join(source, "dataset_mapping.pkl"), "rb") as handle:
            mapping = pickle.load(handle)
        mappings.update({file: os.path.relpath(os.path.join(source, rel), output_abs) for file, rel in mapping.items()})
    _save_index(Path(output_abs), summaries, mappings)
    return mappings


def _converter_tracks(data: dict[str, Any], dataset: str, rename: dict[str, str] | None = None) -> dict[str, Any]:
    """``data``'s tracks as the Waymo / Argoverse 2 converters store them: sizes [T], metadata with the dataset."""
    tracks = {}
    for track_id, track in data["tracks"].items():
        new_id = (rename or {}).get(track_id, track_id)
        state = dict(track["state"])
        for key in ("length", "width", "height"):
            state[key] = np.asarray(state[key], np.float32).reshape(-1)
        tracks[new_id] = {"type": track["type"], "state": state, "metadata": {
            "track_length": len(state["valid"]), "type": track["type"], "object_id": new_id, "dataset": dataset}}
    return tracks


def scenarionet_waymo_scenario(scenario_id: str = "7e8422433c66cc13", steps: int = 91,
                               current: int = 10) -> dict[str, Any]:
    """``scenarionet_scenario`` as ScenarioNet's Waymo converter writes it: metadata ``ts`` (float32 s) and no
    ``sample_rate``; sizes [T]; an extra road line of Waymo type 0 (``UNKNOWN``)."""
    data = scenarionet_scenario(scenario_id, steps, current)
    xs = np.linspace(-20.0, 80.0, 101)
    data["map_features"]["106"] = {"type": "UNKNOWN", "polyline": np.stack(
        [xs, np.full(101, 5.25), np.zeros(101)], axis=1).astype(np.float32)}
    tracks = _converter_tracks(data, "waymo")
    metadata = {
        "id": scenario_id, "coordinate": "waymo", "ts": np.asarray([k * 0.1 for k in range(steps)], dtype=np.float32),
        "metadrive_processed": False, "sdc_id": "ego", "dataset": "waymo", "scenario_id": scenario_id,
        "source_file": "training_20s.tfrecord-00014-of-01000", "track_length": steps, "current_time_index": current,
        "sdc_track_index": 0, "objects_of_interest": [],
        "tracks_to_predict": data["metadata"]["tracks_to_predict"],
        "object_summary": {}, "number_summary": {}}  # update_summaries fills these; the reader does not read them
    return {"id": scenario_id, "version": "v1.2", "length": steps, "metadata": metadata, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": data["map_features"]}


def scenarionet_av2_scenario(scenario_id: str = "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
                             lanes: int = 3) -> dict[str, Any]:
    """A ScenarioNet Argoverse 2 conversion (110 steps, now = 49, ``ts`` = arange(110) / 10, no ``sample_rate``).

    ``lanes`` parallel lanes 3.5 m apart along x; as ``extract_map_features`` does, each lane segment
    ``id`` has its left mark stored as ``id + max_id + 1`` and its right one as ``id + max_id + 2``;
    mark types: lane 0's right mark solid white, every other mark ``UNKNOWN_LINE`` (AV2 NONE /
    UNKNOWN / SOLID_BLUE). Lane k's left mark lies at y = 3.5 k + 1.75, its right one at 3.5 k - 1.75.
    """
    steps, focal = 110, "15823"
    data = scenarionet_scenario(scenario_id, steps, 49)
    tracks = _converter_tracks(data, "av2", rename={"ego": "AV", "201": focal})
    ids = [31000000 + 17 * k for k in range(lanes)]
    max_id = max(ids)
    xs = np.linspace(-20.0, 180.0, 21)  # 10 m apart: one piece per polyline
    features: dict[str, Any] = {}
    for k, seg in enumerate(ids):
        y = 3.5 * k
        left = "UNKNOWN_LINE"
        right = "ROAD_LINE_SOLID_SINGLE_WHITE" if k == 0 else "UNKNOWN_LINE"
        features[str(seg + max_id + 1)] = {"type": left, "polyline": np.stack(
            [xs, np.full(len(xs), y + 1.75), np.zeros(len(xs))], axis=1).astype(np.float32)}
        features[str(seg + max_id + 2)] = {"type": right, "polyline": np.stack(
            [xs, np.full(len(xs), y - 1.75), np.zeros(len(xs))], axis=1).astype(np.float32)}
        features[str(seg)] = {
            "speed_limit_mph": 85.0, "speed_limit_kmh": 85.0 * 1.609344, "type": "LANE_SURFACE_STREET",
            "polyline": np.stack([xs, np.full(len(xs), y), np.zeros(len(xs))], axis=1).astype(np.float32),
            "interpolating": True, "entry_lanes": [], "exit_lanes": [], "left_boundaries": [], "right_boundaries": [],
            "left_neighbor": [], "right_neighbor": [], "width": np.zeros([len(xs), 2], dtype=np.float32)}
    features["9001"] = {"type": "CROSSWALK", "polygon": np.array(
        [[90.0, -3.0], [94.0, -3.0], [94.0, 10.0], [90.0, 10.0]], dtype=np.float32)}
    metadata = {
        "id": scenario_id, "coordinate": "waymo", "ts": np.array(list(range(steps))) / 10, "metadrive_processed": False,
        "sdc_id": "AV", "dataset": "av2", "scenario_id": scenario_id, "source_file": scenario_id, "track_length": steps,
        "current_time_index": 49, "sdc_track_index": focal, "objects_of_interest": [focal],
        "tracks_to_predict": {focal: {"track_index": list(tracks).index(focal), "track_id": focal, "difficulty": 0,
                                      "object_type": "VEHICLE"}},
        "object_summary": {}, "number_summary": {}}
    return {"id": scenario_id, "version": "av2", "length": steps, "metadata": metadata, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": features}


# ----------------------------------------------------------------------------- Argoverse 2 junctions (issue: map budget)


def av2_junction_lanes(center: tuple[float, float], first_id: int, seed: int = 0, lanes_per_way: int = 3,
                       reach: float = 60.0, segment: float = 15.0) -> dict[str, Any]:
    """Two roads crossing at ``center``, as a real AV2 intersection map: each road ``lanes_per_way`` lanes
    in each direction, in ``segment`` m lane segments out to ``reach`` m. Neighbouring lanes share a
    boundary, but each stores it itself, in its own driving direction and with its own vertices
    (3-6 points, 1-4 cm apart from the neighbour's copy), as real map archives do."""
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    lane_id = first_id
    for axis in (np.array([1.0, 0.0]), np.array([0.0, 1.0])):
        normal = np.array([-axis[1], axis[0]])
        for direction in (1.0, -1.0):
            for k in range(lanes_per_way):
                for start in np.arange(-reach, reach, segment):
                    def bound(offset: float) -> np.ndarray:
                        s = np.sort(np.concatenate([[0.0, segment], rng.uniform(0.0, segment, int(rng.integers(1, 5)))]))
                        points = np.asarray(center) + (start + s)[:, None] * axis + offset * normal
                        points = points + rng.uniform(0.01, 0.04, points.shape) * rng.choice([-1.0, 1.0], points.shape) / np.sqrt(2)
                        return points if direction > 0 else points[::-1]
                    # lane k of this direction lies between offsets k*3.5 and (k+1)*3.5 on its own side
                    inner, outer = direction * 3.5 * k, direction * 3.5 * (k + 1)
                    left, right = (bound(inner), bound(outer)) if direction > 0 else (bound(outer), bound(inner))
                    out[str(lane_id)] = {
                        "id": lane_id, "is_intersection": bool(abs(start) < segment), "lane_type": "VEHICLE",
                        "left_lane_boundary": _xyz_cm(left, 10.0), "right_lane_boundary": _xyz_cm(right, 10.0),
                        "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "SOLID_WHITE",
                        "left_neighbor_id": None, "right_neighbor_id": None, "predecessors": [], "successors": []}
                    lane_id += 1
    return out


def av2_junction_crossings(center: tuple[float, float], first_id: int) -> dict[str, Any]:
    """A pedestrian crossing on each arm of a junction, 14-18 m from its centre."""
    cx, cy = center
    out = {}
    for k, (dx, dy) in enumerate(((16.0, 0.0), (-16.0, 0.0), (0.0, 16.0), (0.0, -16.0))):
        along = np.array([0.0, 1.0]) if dx else np.array([1.0, 0.0])
        across = np.array([1.0, 0.0]) if dx else np.array([0.0, 1.0])
        base = np.array([cx + dx, cy + dy]) - 2.0 * across - 12.0 * along
        out[str(first_id + k)] = {"edge1": _xyz_cm(np.array([base, base + 24.0 * along]), 10.0),
                                  "edge2": _xyz_cm(np.array([base + 4.0 * across, base + 4.0 * across + 24.0 * along]), 10.0),
                                  "id": first_id + k}
    return out


AV2_FAR_ID = "0b2e9f6c-3d1a-4c8e-9f27-5e6d4a1b8c03"  # scenario ids are UUIDs in the release


def write_av2_far_agents_scenario(folder: Path, scenario_id: str = AV2_FAR_ID, distance: float = 100.0) -> Path:
    """The Argoverse 2 case that starved the focal agent's map: the focal vehicle at a busy junction at
    the origin, the AV and three scored agents at another junction ``distance`` m away, each junction
    with ~200 lane segments and boundaries, so the two compete for the polyline budget."""
    far = (distance, 0.0)
    tracks = [(Track("AV", "vehicle", (far[0] - 5.0, 1.75), (8.0, 0.0)), 1),
              (Track("1001", "vehicle", (0.0, 1.75), (6.0, 0.0)), 3)]
    tracks += [(Track(str(1100 + k), "vehicle", (far[0] + 4.0 * k, -1.75 - 3.5 * (k % 2)), (-5.0, 0.0)), 2) for k in range(3)]
    path = write_av2_scenario(folder, scenario_id, tracks=tracks, with_map=False)
    lanes = av2_junction_lanes((0.0, 0.0), 10_000, seed=1)
    lanes.update(av2_junction_lanes(far, 20_000, seed=2))
    crossings = {**av2_junction_crossings((0.0, 0.0), 70_000), **av2_junction_crossings(far, 71_000)}
    area = {"9001": {"area_boundary": _xyz_cm(np.array([[-60.0, -60.0], [far[0] + 60.0, -60.0], [far[0] + 60.0, 60.0],
                                                         [-60.0, 60.0]]), 10.0), "id": 9001}}
    (path.parent / f"log_map_archive_{scenario_id}.json").write_text(
        json.dumps({"lane_segments": lanes, "pedestrian_crossings": crossings, "drivable_areas": area}, sort_keys=True))
    return path
