"""No information from future cells reaches a reader's history cells, agent types or scene frame.

For each reader: a fixture is written twice, the second time with every future row altered (positions,
headings, velocities, the speeds that could decide a type, even a future object type); both must give
the same history states, validity, agent types, roles and scene frames. Each fixture holds the agents
that used to leak: a track that starts at the last history step (its velocity came from the first
future position), a slow agent (its heading came from where it goes), a pedestrian that is fast only
in the future (it turned into a cyclist).
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import reader_fixtures as F

from rmp.data.readers import argoverse1 as av1
from rmp.data.readers import argoverse2 as av2
from rmp.data.readers import interaction as inter
from rmp.data.readers import nuscenes as nusc
from rmp.data.readers import scenarionet as snet
from rmp.scenario import Scenario, anchor_frame

RNG_SEED = 11


def assert_history_identical(a: Scenario, b: Scenario) -> None:
    h = a.history_steps
    assert a.track_ids.tolist() == b.track_ids.tolist()
    np.testing.assert_array_equal(a.valid[:, :h], b.valid[:, :h])
    np.testing.assert_array_equal(a.states[:, :h], b.states[:, :h])
    np.testing.assert_array_equal(a.agent_type, b.agent_type)
    assert (a.focal_index, a.ego_index) == (b.focal_index, b.ego_index)
    for anchor in ("focal", "ego"):
        np.testing.assert_array_equal(anchor_frame(a, anchor).as_array(), anchor_frame(b, anchor).as_array())
    np.testing.assert_array_equal(a.map_points, b.map_points)
    # the perturbation did reach the future, so the test tests something
    future = a.valid[:, h:] & b.valid[:, h:]
    assert future.any() and not np.allclose(a.states[:, h:][future], b.states[:, h:][future])


def _offsets(count: int, scale: float = 50.0) -> np.ndarray:
    return np.random.default_rng(RNG_SEED).uniform(-scale, scale, size=(count, 2))


# ----------------------------------------------------------------------------- Argoverse 1


def _av1(tmp_path, perturb: bool) -> Scenario:
    tracks = F.av1_tracks(0) + [
        F.Track("00000000-0000-0000-0000-000000099001", "OTHERS", (2110.0, 690.0), (7.0, -2.0), 19, 49),  # starts at "now"
        F.Track("00000000-0000-0000-0000-000000099002", "OTHERS", (2090.0, 705.0), (0.5, 0.3)),  # slow: 5 cm per step
    ]
    path = F.write_av1_csv(tmp_path / "train" / "data" / "1.csv", tracks, 50)
    F.write_av1_map(tmp_path / "map_files")
    if perturb:
        lines = path.read_text().splitlines()
        stamps = sorted({float(line.split(",")[0]) for line in lines[1:]})
        future = set(stamps[av1.HISTORY_STEPS:])
        offsets = _offsets(len(lines))
        for k, line in enumerate(lines[1:], start=1):
            parts = line.split(",")
            if float(parts[0]) in future:
                parts[3] = repr(float(parts[3]) + float(offsets[k, 0]))
                parts[4] = repr(float(parts[4]) + float(offsets[k, 1]))
                lines[k] = ",".join(parts)
        path.write_text("\n".join(lines) + "\n")
    av1._city_map.cache_clear()
    return av1.read_sequence(path, tmp_path / "map_files")


def test_argoverse1(tmp_path):
    assert_history_identical(_av1(tmp_path / "a", False), _av1(tmp_path / "b", True))


# ----------------------------------------------------------------------------- Argoverse 2


def _av2(tmp_path, perturb: bool) -> Scenario:
    tracks = F.av2_tracks() + [(F.Track("1005", "vehicle", (105.0, 52.0), (8.0, 0.0), 49, 109), 2)]
    path = F.write_av2_scenario(tmp_path, "s1", tracks=tracks)
    if perturb:
        table = pq.read_table(path)
        future = table.column("timestep").to_numpy() >= av2.HISTORY_STEPS
        offsets = _offsets(len(future))
        for name, k in (("position_x", 0), ("position_y", 1), ("velocity_x", 0), ("velocity_y", 1), ("heading", 0)):
            values = table.column(name).to_numpy().copy()
            values[future] += offsets[future, k]
            table = table.set_column(table.schema.get_field_index(name), name, pa.array(values))
        kinds = np.asarray(table.column("object_type").to_pylist(), dtype=object)
        kinds[future] = "bus"  # a type written only on future rows must not decide the agent's type
        table = table.set_column(table.schema.get_field_index("object_type"), "object_type", pa.array(kinds.tolist()))
        pq.write_table(table, path)
    return av2.read_scenario(path)


def test_argoverse2(tmp_path):
    a, b = _av2(tmp_path / "a", False), _av2(tmp_path / "b", True)
    assert_history_identical(a, b)


# ----------------------------------------------------------------------------- INTERACTION


def _interaction_tracks(case: int) -> list[F.Track]:
    return F.interaction_tracks(case) + [
        F.Track("5", "car", (1015.0, 975.0), (4.0, 1.0), 9, 39),  # starts at "now" (frame 10)
        F.Track("6", "pedestrian/bicycle", (1002.0, 995.0), (0.6, 0.2)),  # a slow walker
    ]


def _interaction(tmp_path, perturb: bool) -> Scenario:
    path = F.write_interaction_csv(tmp_path / "train" / f"{F.INTERACTION_SCENARIO}_train.csv", 1, tracks_of=_interaction_tracks)
    F.write_interaction_map(tmp_path / "maps" / f"{F.INTERACTION_SCENARIO}.osm_xy")
    if perturb:
        lines = path.read_text().splitlines()
        offsets = _offsets(len(lines), 20.0)
        for k, line in enumerate(lines[1:], start=1):
            parts = line.split(",")
            if int(parts[2]) > inter.HISTORY_FRAMES:
                for column, offset in ((5, offsets[k, 0]), (6, offsets[k, 1]), (7, offsets[k, 0]), (8, offsets[k, 1])):
                    parts[column] = f"{float(parts[column]) + offset:.3f}"  # a fast future: speeds up to 28 m/s
                if parts[9]:
                    parts[9] = repr(float(parts[9]) + 1.0)
                lines[k] = ",".join(parts)
        path.write_text("\n".join(lines) + "\n")
    inter._map_index.cache_clear()
    return next(iter(inter.read_cases(path)))


def test_interaction(tmp_path):
    a, b = _interaction(tmp_path / "a", False), _interaction(tmp_path / "b", True)
    assert_history_identical(a, b)


# ----------------------------------------------------------------------------- nuScenes


def _nuscenes(tmp_path, perturb: bool) -> Scenario:
    nusc._tables.cache_clear()
    nusc._map_index.cache_clear()
    tokens = F.write_nuscenes(tmp_path)
    current = 3  # the pedestrian b starts at this sample: its first cell is "now"
    if perturb:
        path = tmp_path / F.NUSC_VERSION / "sample_annotation.json"
        rows = json.loads(path.read_text())
        future = set(tokens["samples"][current + 1 :])
        offsets = _offsets(len(rows))
        for k, row in enumerate(rows):
            if row["sample_token"] in future:
                row["translation"][0] += offsets[k, 0]
                row["translation"][1] += offsets[k, 1]
                row["rotation"] = [0.0, 0.0, 0.0, 1.0]
                row["size"] = [row["size"][1] * 2, row["size"][0] * 2, row["size"][2]]
        path.write_text(json.dumps(rows))
    tables = nusc.load_tables(tmp_path, F.NUSC_VERSION)
    return nusc.build_scenario(tables, tokens["instances"]["b"], tokens["samples"][current], tmp_path)


def test_nuscenes(tmp_path):
    a, b = _nuscenes(tmp_path / "a", False), _nuscenes(tmp_path / "b", True)
    assert_history_identical(a, b)
    focal = a.states[a.focal_index, a.history_steps - 1]
    assert a.valid[a.focal_index, : a.history_steps].sum() == 1 and focal[3] == focal[4] == 0.0  # no past: velocity 0


# ----------------------------------------------------------------------------- ScenarioNet


def _scenarionet(perturb: bool, past: int = 4) -> Scenario:
    data = F.scenarionet_nuscenes_scenario(past)
    current = data["length"] - 61
    if perturb:
        offsets = _offsets(len(data["tracks"]))
        for k, track in enumerate(data["tracks"].values()):
            state = track["state"]
            valid = state["valid"].astype(bool)
            future = valid & (np.arange(len(valid)) > current)
            drift = np.cumsum(future)[:, None] * offsets[k] * 0.01  # a smooth but different future
            state["position"][:, :2] += np.where(future[:, None], drift, 0.0)
            state["heading"][future] += 1.0
            velocity = np.zeros_like(state["velocity"])  # the converter's forward difference, recomputed
            velocity[:-1] = (state["position"][1:, :2] - state["position"][:-1, :2]) / 0.1
            velocity[~valid] = 0.0
            velocity[:-1][~valid[1:]] = 0.0
            velocity[-1] = 0.0
            state["velocity"] = velocity
    return snet.build_scenario(pickle.loads(pickle.dumps(data)), "x.pkl")


@pytest.mark.parametrize("past", [4, 1])
def test_scenarionet(past):
    a, b = _scenarionet(False, past), _scenarionet(True, past)
    assert a.metadata["velocity"] == "positions"
    assert_history_identical(a, b)
