from __future__ import annotations

import json
import math

import numpy as np
import pytest
import reader_fixtures as F
from reader_checks import round_trip

from rmp.data.readers import ReaderError, convert_dataset
from rmp.data.readers import nuscenes as nusc
from rmp.scenario import HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, PolylineType


@pytest.fixture()
def root(tmp_path):
    nusc._tables.cache_clear()
    nusc._map_index.cache_clear()
    tokens = F.write_nuscenes(tmp_path)
    return tmp_path, tokens


def test_values_and_frames(root):
    path, tokens = root
    scenario = nusc.read_pair(path, tokens["pairs"][0]).validate()  # instance a at sample 6
    assert (scenario.history_steps, scenario.future_steps, scenario.time_step) == (5, 12, 0.5)
    focal = scenario.states[scenario.focal_index]
    track = F.nuscenes_tracks()[0][0]
    for step in range(17):
        x, y = track.position(6 - 4 + step, 0.5)
        assert focal[step, X] == pytest.approx(x, abs=1e-3) and focal[step, Y] == pytest.approx(y, abs=1e-3)
    assert np.allclose(focal[:, HEADING], math.atan2(2, 4), atol=1e-5)
    assert np.allclose(focal[1:, [VX, VY]], [4.0, 2.0], atol=1e-3)
    assert np.allclose(focal[:, [LENGTH, WIDTH]], [4.6, 1.9])



def test_annotation_missing_in_one_keyframe_leaves_exactly_that_cell_invalid(root):
    # an instance not annotated in one sample: its prev / next links skip that sample (as in the real
    # tables); the grid keeps one column per keyframe of the scene, so nothing after the gap shifts
    path, tokens = root
    table = path / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(table.read_text())
    instance, gap = tokens["instances"]["a"], tokens["samples"][8]
    dropped = next(r for r in rows if r["instance_token"] == instance and r["sample_token"] == gap)
    by_token = {r["token"]: r for r in rows}
    by_token[dropped["prev"]]["next"] = dropped["next"]
    by_token[dropped["next"]]["prev"] = dropped["prev"]
    rows.remove(dropped)
    table.write_text(json.dumps(rows))
    nusc._tables.cache_clear()
    scenario = nusc.read_pair(path, f"{instance}_{tokens['samples'][6]}").validate()
    focal, valid = scenario.states[scenario.focal_index], scenario.valid[scenario.focal_index]
    assert np.flatnonzero(~valid).tolist() == [6]  # sample 8 = step 6 (history starts at sample 2)
    track = F.nuscenes_tracks()[0][0]
    for step in np.flatnonzero(valid):
        x, y = track.position(6 - 4 + step, 0.5)
        assert focal[step, X] == pytest.approx(x, abs=1e-3) and focal[step, Y] == pytest.approx(y, abs=1e-3)
    assert np.allclose(focal[7, [VX, VY]], [4.0, 2.0], atol=1e-3)  # differenced across the 1 s gap

def test_roles_types_partial(root):
    path, tokens = root
    scenario = nusc.read_pair(path, tokens["pairs"][1])  # instance b (pedestrian, samples 3..15) at sample 8
    ids = list(scenario.track_ids)
    assert ids[scenario.focal_index] == tokens["instances"]["b"] and ids[scenario.ego_index] == nusc.EGO_ID
    assert scenario.scored.sum() == 1 and scenario.scored[scenario.focal_index]
    kinds = dict(zip(ids, scenario.agent_type.tolist()))
    assert kinds[tokens["instances"]["a"]] == AgentType.VEHICLE
    assert kinds[tokens["instances"]["b"]] == AgentType.PEDESTRIAN
    assert kinds[tokens["instances"]["c"]] == AgentType.CYCLIST
    assert tokens["instances"]["d"] not in ids  # traffic cone dropped by default
    valid_b = scenario.valid[scenario.focal_index]
    assert valid_b[:12].all() and not valid_b[12:].any()  # samples 4..15 of 4..20; scene ends at 19
    with_static = nusc.build_scenario(nusc._tables(str(path), "v1.0-mini"), tokens["instances"]["b"],
                                      tokens["samples"][8], path, include_static=True)
    assert tokens["instances"]["d"] in list(with_static.track_ids)


def test_map(root):
    path, tokens = root
    scenario = nusc.read_pair(path, tokens["pairs"][0])
    kinds = scenario.map_type.tolist()
    assert kinds.count(PolylineType.LANE_CENTERLINE) == 1
    assert kinds.count(PolylineType.LANE_BOUNDARY) == 2
    assert kinds.count(PolylineType.ROAD_EDGE) == 1 and kinds.count(PolylineType.CROSSWALK) == 1
    lane = scenario.map_points[kinds.index(0)][scenario.map_valid[kinds.index(0)]]
    assert lane[0] == pytest.approx([380.0, 1100.0]) and lane[-1] == pytest.approx([430.0, 1110.0], abs=1e-4)
    arc = lane[lane[:, 0] > 420.0]
    np.testing.assert_allclose(np.linalg.norm(arc - [420.0, 1110.0], axis=1), 10.0, atol=1e-4)


def test_splits_and_plan(root):
    path, tokens = root
    plan = nusc.plan(path, "mini_val")  # the fixture's scene is scene-0103, a mini_val scene
    assert [f"{i.instance}_{i.sample}" for i in plan.items] == tokens["pairs"]
    with pytest.raises(ReaderError, match="no prediction pairs"):
        nusc.plan(path, "mini_train")
    assert len(nusc.plan(path, "all").items) == 3
    split_file = path / "splits.json"
    split_file.write_text(json.dumps({"train": [f"other-{k}" for k in range(200)] + ["scene-0103"]}))
    assert len(nusc.plan(path, "train", scene_split_file=split_file).items) == 3
    with pytest.raises(ReaderError, match="no prediction pairs"):
        nusc.plan(path, "train_val", scene_split_file=split_file)


def test_round_trip(root, tmp_path):
    path, _ = root
    plan = nusc.plan(path, "mini_val")
    scenario = next(iter(plan.convert(plan.items[0])))
    round_trip(tmp_path / "cache", plan.items[:1], plan.convert, scenario, source="nuscenes", split="mini_val")


def test_bad_inputs(root, tmp_path):
    path, tokens = root
    instance_a = tokens["instances"]["a"]
    with pytest.raises(ReaderError, match="no focal agent"):
        nusc.read_pair(path, f"{tokens['instances']['b']}_{tokens['samples'][1]}")  # b appears from sample 3
    table = path / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(table.read_text())
    rows[6]["translation"][0] = float("nan")  # a's annotation in sample 6: the pair's focal now
    table.write_text(json.dumps(rows))
    nusc._tables.cache_clear()
    with pytest.raises(ReaderError, match="record 6 .*NaN"):
        nusc.read_pair(path, f"{instance_a}_{tokens['samples'][6]}")
    table.write_text(json.dumps(rows)[:1000])
    nusc._tables.cache_clear()
    with pytest.raises(ReaderError, match="sample_annotation.json: not valid JSON"):
        nusc.read_pair(path, f"{instance_a}_{tokens['samples'][6]}")


def test_missing_map(root, tmp_path):
    path, tokens = root
    (path / "maps" / "expansion" / "singapore-onenorth.json").unlink()
    with pytest.raises(ReaderError, match="map expansion not found"):
        nusc.read_pair(path, tokens["pairs"][0])
    scenario = nusc.read_pair(path, tokens["pairs"][0], require_map=False)
    assert len(scenario.map_type) == 0
    summary = convert_dataset("nuscenes", path, tmp_path / "out", "mini_val", progress=False)
    assert summary.count == 0 and len(summary.skipped) == 3


def test_the_ego_is_the_recording_vehicle_at_its_lidar_keyframe_poses(root):
    path, tokens = root
    scenario = nusc.read_pair(path, tokens["pairs"][0]).validate()  # instance a at sample 6: samples 2..18
    ego = scenario.ego_index
    assert scenario.track_ids[ego] == "ego" and ego != scenario.focal_index
    assert scenario.agent_type[ego] == AgentType.VEHICLE and not scenario.scored[ego]
    assert scenario.valid[ego].all()
    for step in range(17):
        x, y, yaw = F.nuscenes_ego_pose(step + 2)  # the LIDAR_TOP keyframe's pose, not the camera's or a sweep's
        assert scenario.states[ego, step, [X, Y]] == pytest.approx([x, y], abs=1e-3)
        assert scenario.states[ego, step, HEADING] == pytest.approx(yaw, abs=1e-5)
    assert np.allclose(scenario.states[ego, :, [LENGTH, WIDTH]].T, nusc.EGO_SIZE)
    x0, y0, _ = F.nuscenes_ego_pose(6)
    x1, y1, _ = F.nuscenes_ego_pose(7)
    assert scenario.states[ego, 5, [VX, VY]] == pytest.approx([(x1 - x0) / 0.5, (y1 - y0) / 0.5], abs=1e-3)  # backward
    assert np.allclose(scenario.states[ego, 0, [VX, VY]], 0.0)  # its first cell: nothing to difference with
    from rmp.occlusion.labelling import recording_observer

    assert recording_observer({"extra": nusc.plan(path, "mini_val").extra})  # label-occlusion observes from it


def test_without_the_sensor_tables_the_focal_agent_is_the_ego(tmp_path):
    nusc._tables.cache_clear()
    tokens = F.write_nuscenes(tmp_path, with_ego=False)
    scenario = nusc.read_pair(tmp_path, tokens["pairs"][0]).validate()
    assert scenario.ego_index == scenario.focal_index and "ego" not in list(scenario.track_ids)
    from rmp.occlusion.labelling import recording_observer

    assert not recording_observer({"extra": nusc.plan(tmp_path, "mini_val").extra})  # a random vehicle observes


def test_a_bad_or_missing_ego_pose_costs_its_cell_and_at_the_current_step_the_ego_role(root):
    path, tokens = root
    table = path / "v1.0-mini" / "ego_pose.json"
    poses = json.loads(table.read_text())
    lidar = {record["ego_pose_token"]: record["sample_token"]
             for record in json.loads((path / "v1.0-mini" / "sample_data.json").read_text())
             if record["is_key_frame"] and "LIDAR_TOP" in record["filename"]}
    by_sample = {lidar[pose["token"]]: pose for pose in poses if pose["token"] in lidar}
    by_sample[tokens["samples"][9]]["translation"][1] = float("nan")  # step 7 of the pair at sample 6
    poses.remove(by_sample[tokens["samples"][10]])  # the current step of the pair at sample 10
    table.write_text(json.dumps(poses))
    nusc._tables.cache_clear()
    scenario = nusc.read_pair(path, tokens["pairs"][0]).validate()
    ego = scenario.ego_index
    assert scenario.track_ids[ego] == "ego"
    assert np.flatnonzero(~scenario.valid[ego]).tolist() == [7, 8]  # samples 9 (NaN) and 10 (no pose)
    notes = scenario.metadata["notes"]
    assert any("ego pose at step 7" in note and "NaN" in note and "ego_pose.json: record" in note for note in notes)
    assert any("ego pose at step 8" in note and "not found" in note for note in notes)
    later = nusc.read_pair(path, tokens["pairs"][2]).validate()  # instance a at sample 10: no pose there
    assert later.ego_index == later.focal_index and "ego" in list(later.track_ids)
    assert any("no ego pose at the current sample" in note for note in later.metadata["notes"])


def test_tables_are_streamed_across_chunk_boundaries(tmp_path):
    rows = [{"token": f"t{k}", "values": [k, k / 3], "name": "x" * (k % 7), "nested": {"a": [1, {"b": "]"}]}} for k in range(50)]
    path = tmp_path / "table.json"
    for text in (json.dumps(rows), json.dumps(rows, indent=2), "[]", " [ ] "):
        path.write_text(text)
        expected = json.loads(text)
        for chunk in (1, 7, 64, 1 << 20):
            assert [record for _, record in nusc.iter_records(path, chunk)] == expected
    path.write_text(json.dumps(rows)[:500])
    with pytest.raises(ReaderError, match=r"table.json: not valid JSON at record \d"):
        list(nusc.iter_records(path, 16))
    path.write_text('[{"a": 1} {"a": 2}]')
    with pytest.raises(ReaderError, match="after record 0: expected ',' or ']'"):
        list(nusc.iter_records(path, 4))
    path.write_text('{"a": 1}')
    with pytest.raises(ReaderError, match="expected a list of records"):
        list(nusc.iter_records(path))


def test_a_sample_data_record_without_its_fields_is_refused_naming_it(root):
    path, tokens = root
    table = path / "v1.0-mini" / "sample_data.json"
    rows = json.loads(table.read_text())
    del rows[5]["calibrated_sensor_token"]
    table.write_text(json.dumps(rows))
    nusc._tables.cache_clear()
    with pytest.raises(ReaderError, match=r"sample_data.json: record 5 \(token sd.*\): lacks field 'calibrated_sensor_token'"):
        nusc.read_pair(path, tokens["pairs"][0])
