from __future__ import annotations

import math

import numpy as np
import pytest
import reader_fixtures as F
from reader_checks import round_trip

from rmp.data.readers import ReaderError, convert_dataset
from rmp.data.readers import interaction as inter
from rmp.scenario import DEFAULT_SIZE, HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, PolylineType

CSV = "train/DR_USA_Intersection_EP0_train.csv"


@pytest.fixture()
def root(tmp_path):
    for split in ("train", "val", "test"):
        F.write_interaction_dataset(tmp_path, split, cases=2)
    return tmp_path


def _cases(root, name=CSV, **options):
    return list(inter.read_cases(root / name, **options))


def test_values_and_roles(root):
    scenarios = _cases(root)
    assert len(scenarios) == 2
    scenario = scenarios[1].validate()
    assert scenario.scenario_id == "DR_USA_Intersection_EP0_train_2"
    assert (scenario.history_steps, scenario.future_steps, scenario.time_step) == (10, 30, 0.1)
    ids = list(scenario.track_ids)
    assert ids == ["1", "2", "3", "4"]
    car = scenario.states[0]
    assert car[9, X] == pytest.approx(1006.0 + 5.0 * 0.9, abs=1e-3) and car[9, Y] == pytest.approx(980.0)
    assert np.allclose(car[:, [VX, VY]], [5.0, 0.0]) and np.allclose(car[:, HEADING], 0.0)
    assert np.allclose(car[:, [LENGTH, WIDTH]], [4.8, 1.9])
    ped = scenario.states[2]
    assert scenario.agent_type.tolist() == [AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.VEHICLE]
    assert np.allclose(ped[1:, HEADING], math.atan2(1, 1), atol=1e-3)
    assert ped[0, LENGTH] == pytest.approx(DEFAULT_SIZE[AgentType.PEDESTRIAN][0])
    # scored: cars present at frame 10 and frame 40; focal = first scored = ego (no ego in drone data)
    assert scenario.scored.tolist() == [True, True, False, False]
    assert scenario.focal_index == scenario.ego_index == 0


def test_partial_tracks(root):
    scenario = _cases(root)[0]
    partial = scenario.valid[3]
    assert partial[5:26].all() and not partial[:5].any() and not partial[26:].any()


def test_map(root):
    scenario = _cases(root)[0]
    kinds = scenario.map_type.tolist()
    assert kinds.count(PolylineType.LANE_BOUNDARY) == 3  # line_thin x2 + virtual
    assert kinds.count(PolylineType.ROAD_EDGE) == 1 and kinds.count(PolylineType.CROSSWALK) == 1
    assert kinds.count(PolylineType.LANE_CENTERLINE) == 2  # two lanelets; the traffic sign is dropped
    lanes = [p[v] for p, v, k in zip(scenario.map_points, scenario.map_valid, kinds) if k == 0]
    np.testing.assert_allclose(sorted(lane[:, 1].mean() for lane in lanes), [980.0, 984.0], atol=1e-4)
    for lane in lanes:  # the reversed curbstone is flipped, so the centreline stays straight
        np.testing.assert_allclose(lane[:, 1], lane[0, 1], atol=1e-4)


def test_latlon_map(root, tmp_path):
    path = F.write_interaction_map(tmp_path / "m.osm", metric=False)
    lines, _ = inter.read_map(path)
    xy = inter.latlon_to_local(np.array([0.0]), np.array([0.001]))
    assert xy[0, 0] == pytest.approx(111.427, abs=0.01) and abs(xy[0, 1]) < 1e-6
    assert all(np.isfinite(line).all() for line in lines)


def test_five_hertz(root):
    scenario = _cases(root, sample_rate_hz=5)[0].validate()
    assert (scenario.history_steps, scenario.future_steps, scenario.time_step) == (5, 15, 0.2)
    car = F.interaction_tracks(1)[0]
    assert scenario.states[0, 4, X] == pytest.approx(car.position(9, 0.1)[0], abs=1e-3)  # current frame 10
    assert scenario.states[0, 5, X] == pytest.approx(car.position(11, 0.1)[0], abs=1e-3)


def test_test_split(root):
    scenario = _cases(root, "test_multi-agent/DR_USA_Intersection_EP0_obs.csv")[0].validate()
    assert scenario.valid[:, :10].any() and not scenario.valid[:, 10:].any()
    assert scenario.scored.tolist() == [True, False, True, False]  # track_to_predict
    assert scenario.track_ids[scenario.focal_index] == "1"


def test_round_trip(root, tmp_path):
    plan = inter.plan(root, "val")
    assert len(plan.items) == 2
    scenario = next(iter(plan.convert(plan.items[0])))
    round_trip(tmp_path / "cache", plan.items[:1], plan.convert, scenario, source="interaction", split="val")


@pytest.mark.parametrize("breakage", ["truncate", "header", "garbage", "nan", "no_focal", "car_without_psi"])
def test_bad_files(root, breakage):
    path = root / CSV
    text = path.read_text()
    lines = text.splitlines()
    if breakage == "truncate":
        path.write_text(text[: len(text) // 3])
    elif breakage == "header":
        path.write_text(text.replace("case_id,track_id", "case,track"))
    elif breakage == "garbage":
        path.write_bytes(bytes(range(256)) * 8)
    elif breakage == "nan":
        parts = lines[5].split(",")
        parts[5] = "nan"
        lines[5] = ",".join(parts)
        path.write_text("\n".join(lines) + "\n")
    elif breakage == "no_focal":  # every track absent at the current frame 10
        keep = [lines[0]] + [line for line in lines[1:] if int(line.split(",")[2]) != 10]
        path.write_text("\n".join(keep) + "\n")
    elif breakage == "car_without_psi":
        parts = lines[1].split(",")
        parts[9] = ""
        lines[1] = ",".join(parts)
        path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ReaderError) as error:
        _cases(root)
    text = str(error.value)
    assert str(path) in text
    if breakage in ("nan", "car_without_psi"):
        assert ("line 6" if breakage == "nan" else "line 2") in text
    if breakage == "no_focal":
        assert "no focal" in text


def test_missing_map_is_skipped(root, tmp_path):
    (root / "maps" / "DR_USA_Intersection_EP0.osm_xy").unlink()
    with pytest.raises(ReaderError, match="map not found"):
        _cases(root)
    summary = convert_dataset("interaction", root, tmp_path / "out", "train", progress=False)
    assert summary.count == 0 and len(summary.skipped) == 2 and "case_1" in summary.skipped[0]["item"]


def test_unreadable_file_is_listed_and_skipped(root, tmp_path):
    (root / "val" / "DR_USA_Roundabout_FT_val.csv").write_bytes(b"\x00\xff" * 50)
    summary = convert_dataset("interaction", root, tmp_path / "out", "val", progress=False)
    assert summary.count == 2 and len(summary.skipped) == 1 and "Roundabout_FT" in summary.skipped[0]["item"]
