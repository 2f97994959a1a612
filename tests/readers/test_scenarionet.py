from __future__ import annotations

import pickle

import numpy as np
import pytest
import reader_fixtures as F
from reader_checks import round_trip

from rmp.data.readers import ReaderError, convert_dataset
from rmp.data.readers import scenarionet as snet
from rmp.scenario import HEADING, LENGTH, VX, X, Y, AgentType, PolylineType

NAME = "sd_waymo_v1.2_scenario_0.pkl"


@pytest.fixture()
def root(tmp_path):
    F.write_scenarionet(tmp_path / "data", count=2)
    return tmp_path / "data"


def test_values_roles_and_frames(root):
    scenario = snet.read_scenario(root, NAME).validate()
    assert (scenario.history_steps, scenario.future_steps, scenario.time_step) == (11, 80, 0.1)
    ids = list(scenario.track_ids)
    assert ids[scenario.ego_index] == "ego" and ids[scenario.focal_index] == "201"
    assert scenario.scored.tolist() == [False, True, True, False]
    assert scenario.agent_type.tolist() == [AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.OTHER]
    focal = scenario.states[1]
    assert focal[10, X] == pytest.approx(20.0 + 8.0) and focal[10, Y] == pytest.approx(3.5 + 0.5)
    assert focal[0, LENGTH] == pytest.approx(4.5) and focal[0, VX] == pytest.approx(8.0)
    assert np.allclose(focal[:, HEADING], np.arctan2(0.5, 8.0), atol=1e-6)
    ped = scenario.valid[2]
    assert ped[5:61].all() and not ped[:5].any() and not ped[61:].any()


def test_map(root):
    scenario = snet.read_scenario(root, NAME)
    kinds = sorted(scenario.map_type.tolist())
    assert kinds == [PolylineType.LANE_CENTERLINE, PolylineType.LANE_BOUNDARY, PolylineType.ROAD_EDGE, PolylineType.CROSSWALK]
    crossing = scenario.map_points[scenario.map_type == PolylineType.CROSSWALK][0]
    assert crossing[4] == pytest.approx([40.0, -5.0])  # closed polygon


def test_other_horizons_are_aligned(root):
    data = F.scenarionet_scenario(steps=50, current=20)
    scenario = snet.build_scenario(data, "x.pkl", history_steps=11, future_steps=80)
    assert scenario.states.shape[1] == 91
    assert scenario.states[0, 10, X] == pytest.approx(10.0 * 2.0)  # current step (source index 20)
    assert not scenario.valid[:, 11 + 29:].any()  # source ends 29 steps after the current one


def test_round_trip(root, tmp_path):
    plan = snet.plan(root, "train")
    assert (plan.history_steps, plan.future_steps) == (11, 80)
    scenario = next(iter(plan.convert(plan.items[0])))
    round_trip(tmp_path / "cache", plan.items[:1], plan.convert, scenario, source="scenarionet")


def test_refuses_pickles_outside_the_folder(root, tmp_path):
    with open(root / "dataset_mapping.pkl", "wb") as handle:
        pickle.dump({NAME: "../elsewhere", "sd_waymo_v1.2_scenario_1.pkl": "part_0"}, handle)
    with pytest.raises(ReaderError, match="refusing to unpickle"):
        snet.read_scenario(root, NAME)
    summary = convert_dataset("scenarionet", root, tmp_path / "out", "train", progress=False)
    assert summary.count == 1 and "refusing" in summary.skipped[0]["reason"]


def test_bad_inputs(root):
    path = root / "part_0" / NAME
    data = F.scenarionet_scenario()
    data["tracks"]["201"]["state"]["position"][3, 0] = np.nan
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(ReaderError, match="track 201: NaN state at step 3"):
        snet.read_scenario(root, NAME)
    data = F.scenarionet_scenario()
    data["metadata"]["sdc_id"] = "nobody"
    data["metadata"]["tracks_to_predict"] = {}
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(ReaderError, match="no focal agent"):
        snet.read_scenario(root, NAME)
    path.write_bytes(pickle.dumps(data)[:200])
    with pytest.raises(ReaderError, match="not a readable scenario pickle"):
        snet.read_scenario(root, NAME)
    path.write_bytes(b"garbage bytes")
    with pytest.raises(ReaderError, match=NAME):
        snet.read_scenario(root, NAME)
    data = F.scenarionet_scenario()
    del data["metadata"]["current_time_index"]
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(ReaderError, match="current_time_index"):
        snet.read_scenario(root, NAME)
    assert snet.read_scenario(root, NAME, current_time_index=10).history_steps == 11
    path.unlink()
    with pytest.raises(ReaderError, match="not found"):
        snet.read_scenario(root, NAME)
