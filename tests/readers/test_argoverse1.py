from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import reader_fixtures as F
from reader_checks import round_trip

from rmp.data.cache import CacheError
from rmp.data.readers import ReaderError, add_arguments, convert_dataset, run
from rmp.data.readers import argoverse1 as av1
from rmp.scenario import HEADING, LENGTH, VX, VY, X, Y, AgentType, PolylineType


@pytest.fixture()
def root(tmp_path):
    F.write_av1_dataset(tmp_path, "train", count=3)
    F.write_av1_dataset(tmp_path, "test_obs", count=2)
    return tmp_path


def test_values_roles_and_frames(root):
    scenario = av1.read_sequence(root / "train/data/1.csv").validate()
    tracks = F.av1_tracks(0)
    assert scenario.states.shape == (len(tracks), 50, 7)
    assert (scenario.history_steps, scenario.future_steps, scenario.time_step) == (20, 30, 0.1)
    ids = list(scenario.track_ids)
    assert scenario.track_ids[scenario.ego_index] == F.AV1_AV
    focal = tracks[1]
    assert ids[scenario.focal_index] == focal.track_id
    assert scenario.scored.sum() == 1 and scenario.scored[scenario.focal_index]
    agent = scenario.states[scenario.focal_index]
    for step in (0, 19, 49):
        x, y = focal.position(step, 0.1)
        assert agent[step, X] == pytest.approx(x, abs=1e-3) and agent[step, Y] == pytest.approx(y, abs=1e-3)
    assert np.allclose(agent[1:, HEADING], math.atan2(1.0, 8.0), atol=1e-4)
    assert np.allclose(agent[1:, VX], 8.0, atol=1e-2) and np.allclose(agent[1:, VY], 1.0, atol=1e-2)
    assert np.all(scenario.agent_type == int(AgentType.VEHICLE))
    assert np.all(scenario.states[scenario.valid][:, LENGTH] == pytest.approx(4.5))


def test_partial_tracks(root):
    scenario = av1.read_sequence(root / "train/data/2.csv")
    for track in F.av1_tracks(1):
        k = list(scenario.track_ids).index(track.track_id)
        expected = np.zeros(50, bool)
        expected[list(track.steps(50))] = True
        np.testing.assert_array_equal(scenario.valid[k], expected)
        assert np.all(scenario.states[k, ~expected] == 0)


def test_map_lookup(root):
    scenario = av1.read_sequence(root / "train/data/1.csv")
    lanes = F.av1_lanes()
    assert len(scenario.map_type) == 12  # the far lane is not near the scene
    assert np.all(scenario.map_type == int(PolylineType.LANE_CENTERLINE))
    got = sorted(tuple(np.round(p[v][0], 3)) for p, v in zip(scenario.map_points, scenario.map_valid))
    want = sorted(tuple(np.round(lane[0], 3)) for lane in lanes[:12])
    assert got == want
    whole = av1.read_sequence(root / "train/data/1.csv", map_radius=None)
    assert len(whole.map_type) == 13


def test_test_split_has_no_future(root):
    scenario = av1.read_sequence(root / "test_obs/data/1.csv").validate()
    assert scenario.states.shape[1] == 50
    assert scenario.valid[:, :20].any() and not scenario.valid[:, 20:].any()
    plan = av1.plan(root, "test")
    assert all(item.test for item in plan.items)


def test_round_trip(root, tmp_path):
    plan = av1.plan(root, "train")
    scenario = av1.read_sequence(plan.items[0].path)
    round_trip(tmp_path / "cache", plan.items[:1], plan.convert, scenario, source="argoverse1")


@pytest.mark.parametrize(
    "breakage, message",
    [
        ("truncate", "line"),
        ("header", "header"),
        ("garbage", "av1"),
        ("nan", "line 4"),
        ("no_focal", "no focal"),
        ("city", "CITY_NAME"),
    ],
)
def test_bad_files(root, breakage, message):
    path = root / "train/data/1.csv"
    text = path.read_text()
    lines = text.splitlines()
    if breakage == "truncate":
        path.write_text(text[: len(text) // 2 + 7])
    elif breakage == "header":
        path.write_text(text.replace("TIMESTAMP,TRACK_ID", "TIME,TRACK"))
    elif breakage == "garbage":
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    elif breakage == "nan":
        parts = lines[3].split(",")
        parts[3] = "nan"
        lines[3] = ",".join(parts)
        path.write_text("\n".join(lines) + "\n")
    elif breakage == "no_focal":
        path.write_text(text.replace(",AGENT,", ",OTHERS,"))
    elif breakage == "city":
        path.write_text(text.replace(",PIT", ",XYZ"))
    with pytest.raises(ReaderError) as error:
        av1.read_sequence(path)
    assert str(path) in str(error.value) or breakage == "garbage"
    assert message.lower() in str(error.value).lower() or (breakage == "garbage" and "1.csv" in str(error.value))


def test_missing_map(root):
    (root / "map_files" / "pruned_argoverse_PIT_10314_vector_map.xml").unlink()
    with pytest.raises(ReaderError, match="vector map not found"):
        av1.read_sequence(root / "train/data/1.csv", root / "map_files")


def test_corrupt_map(root, tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "pruned_argoverse_PIT_10314_vector_map.xml").write_text("<ArgoverseVectorMap><node id='1' x='1'")
    with pytest.raises(ReaderError, match="XML"):
        av1.read_sequence(root / "train/data/1.csv", maps)


def test_batch_skips_and_strict(root, tmp_path):
    (root / "train/data/2.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1.0,a,AGENT,1.0")
    summary = convert_dataset("argoverse1", root, tmp_path / "out", "train", progress=False)
    assert summary.count == 2 and len(summary.skipped) == 1
    assert "2.csv" in summary.skipped[0]["item"] and "ReaderError" in summary.skipped[0]["reason"]
    with pytest.raises(CacheError):
        convert_dataset("argoverse1", root, tmp_path / "strict", "train", strict=True, progress=False)


def test_cli_hook(root, tmp_path, capsys):
    (root / "train/data/3.csv").write_text("garbage")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["argoverse1", str(root), str(tmp_path / "cli"), "--split", "train", "--limit", "3"])
    assert run(args) == 0
    out = capsys.readouterr().out
    assert "2 scenarios" in out and "1 items skipped" in out and "3.csv" in out
    args = parser.parse_args(["argoverse1", str(root), str(tmp_path / "cli2"), "--strict"])
    assert run(args) == 1
    args = parser.parse_args(["argoverse1", str(tmp_path / "missing"), str(tmp_path / "cli3")])
    assert run(args) == 2
