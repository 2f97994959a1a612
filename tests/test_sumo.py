"""The embedded SUMO benchmark: conversion, map, planning, failures and an end-to-end run."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from rmp.data import sumo
from rmp.data.cache import ScenarioCache, Skip
from rmp.scenario import HEADING, LENGTH, VX, VY, WIDTH, X, Y, AgentType, PolylineType

CAR_LENGTH, CAR_WIDTH = 5.0, 1.8

# A hand-written network: one two-lane edge along +x, a junction-internal lane, a crossing and
# a walking area (which the map leaves out).
TINY_NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="0,0,105,8" origBoundary="0,0,105,8" projParameter="!"/>
    <edge id=":J_0" function="internal">
        <lane id=":J_0_0" index="0" speed="10.00" length="5.00" shape="100.00,0.00 105.00,0.00"/>
    </edge>
    <edge id=":J_c0" function="crossing" crossingEdges="E">
        <lane id=":J_c0_0" index="0" allow="pedestrian" speed="2.78" length="10.00" width="4.00" shape="102.00,-2.00 102.00,8.00"/>
    </edge>
    <edge id=":J_w0" function="walkingarea">
        <lane id=":J_w0_0" index="0" allow="pedestrian" speed="1.00" length="1.00" width="2.00" shape="100.00,9.00 101.00,9.00 101.00,10.00"/>
    </edge>
    <edge id="E" from="A" to="J" priority="1">
        <lane id="E_1" index="1" speed="13.89" length="100.00" width="3.00" shape="0.00,3.10 100.00,3.10"/>
        <lane id="E_0" index="0" speed="13.89" length="100.00" shape="0.00,0.00 50.00,0.00 100.00,0.00"/>
    </edge>
    <junction id="J" type="priority" x="100.00" y="0.00" incLanes="E_0 E_1" intLanes=":J_0_0" shape="100,0 100,5"/>
</net>
"""

EMPTY_NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="0,0,0,0" origBoundary="0,0,0,0" projParameter="!"/>
</net>
"""


# ----------------------------------------------------------------------------- conversion


def test_fcd_to_states_car_driving_north_and_east():
    x = np.array([10.0, 10.0])
    y = np.array([20.0, 20.0])
    angle = np.array([0.0, 90.0])  # north, east (navigational degrees)
    speed = np.array([3.0, 4.0])
    states = sumo.fcd_to_states(x, y, angle, speed, CAR_LENGTH, CAR_WIDTH)
    north, east = states
    assert north[HEADING] == pytest.approx(math.pi / 2)
    assert (north[X], north[Y]) == pytest.approx((10.0, 20.0 - CAR_LENGTH / 2))
    assert (north[VX], north[VY]) == pytest.approx((0.0, 3.0), abs=1e-12)
    assert east[HEADING] == pytest.approx(0.0, abs=1e-12)
    assert (east[X], east[Y]) == pytest.approx((10.0 - CAR_LENGTH / 2, 20.0))
    assert (east[VX], east[VY]) == pytest.approx((4.0, 0.0), abs=1e-12)
    assert (north[LENGTH], north[WIDTH]) == (CAR_LENGTH, CAR_WIDTH)


def test_fcd_to_states_south_west_wrap_heading():
    states = sumo.fcd_to_states([0.0, 0.0], [0.0, 0.0], [180.0, 270.0], [1.0, 1.0], 2.0, 1.0)
    assert states[0, HEADING] == pytest.approx(-math.pi / 2)
    assert (states[0, X], states[0, Y]) == pytest.approx((0.0, 1.0))  # front at the origin, facing south
    assert abs(states[1, HEADING]) == pytest.approx(math.pi)  # west, wrapped into [-pi, pi)
    assert (states[1, X], states[1, Y]) == pytest.approx((1.0, 0.0))


def test_tracks_from_rows_sorts_sizes_types_and_cuts_jumps():
    # rows out of order; "veh0" jumps 50 m between steps 2 and 3 (a teleport), "ped0" has a gap.
    ids = np.array(["veh0", "ped0", "veh0", "veh0", "veh0", "ped0", "ped0"])
    steps = np.array([1, 0, 0, 2, 3, 1, 3])
    x = np.array([1.0, 5.0, 0.0, 2.0, 52.0, 5.0, 5.0])
    y = np.zeros(7)
    angle = np.array([90.0, 0.0, 90.0, 90.0, 90.0, 0.0, 0.0])
    speed = np.array([10.0, 1.0, 10.0, 10.0, 10.0, 1.0, 1.0])
    tracks = sumo.tracks_from_rows(ids, steps, x, y, angle, speed, {"veh0": "truck", "ped0": "ped"})
    by_id = {str(name): k for k, name in enumerate(tracks.ids)}
    assert set(by_id) == {"veh0", "veh0#1", "ped0", "ped0#1"}
    veh = by_id["veh0"]
    assert (tracks.first[veh], tracks.last[veh]) == (0, 2)
    truck_length, truck_width = sumo.SUMO_DEFAULT_SIZES["truck"]
    rows = tracks.states[tracks.offset[veh] : tracks.offset[veh] + 3]
    np.testing.assert_allclose(rows[:, X], np.array([0.0, 1.0, 2.0]) - truck_length / 2, atol=1e-5)
    np.testing.assert_allclose(rows[:, WIDTH], truck_width)
    assert tracks.agent_type[veh] == AgentType.VEHICLE
    assert tracks.agent_type[by_id["ped0"]] == AgentType.PEDESTRIAN
    assert (tracks.first[by_id["ped0#1"]], tracks.last[by_id["ped0#1"]]) == (3, 3)
    _, valid = tracks.rows(np.array([veh]), np.arange(-1, 4))
    np.testing.assert_array_equal(valid[0], [False, True, True, True, False])


# ----------------------------------------------------------------------------- map


def test_read_network_lanes_boundaries_crossings(tmp_path: Path):
    path = tmp_path / "tiny.net.xml"
    path.write_text(TINY_NET)
    road = sumo.read_network(path, "tiny")
    counts = np.bincount(road.types, minlength=len(PolylineType))
    assert counts[PolylineType.LANE_CENTERLINE] == 3  # two lanes + one internal lane
    assert counts[PolylineType.LANE_BOUNDARY] == 2  # left side of each lane
    assert counts[PolylineType.ROAD_EDGE] == 1  # right side of lane 0
    assert counts[PolylineType.CROSSWALK] == 1
    edge = road.lines[int(np.flatnonzero(road.types == PolylineType.ROAD_EDGE)[0])]
    np.testing.assert_allclose(edge[:, 1], -sumo.DEFAULT_LANE_WIDTH / 2)  # default width 3.2 m
    boundaries = sorted(float(road.lines[i][0, 1]) for i in np.flatnonzero(road.types == PolylineType.LANE_BOUNDARY))
    assert boundaries == pytest.approx([1.6, 3.1 + 1.5])
    crosswalk = road.lines[int(np.flatnonzero(road.types == PolylineType.CROSSWALK)[0])]
    assert crosswalk[:, 0].min() == pytest.approx(100.0) and crosswalk[:, 0].max() == pytest.approx(104.0)

    points, valid, types = road.query(np.array([20.0, 0.0]), 10.0)  # only the first half of the edge
    assert points.shape[0] == valid.shape[0] == types.shape[0] == 5
    assert PolylineType.CROSSWALK not in types
    centre = points[valid][np.abs(points[valid][:, 1]) < 1e-6]  # lane 0's centreline, cut at its 50 m vertex
    assert len(centre) == 2 and centre[:, 0].max() == pytest.approx(50.0)
    points, valid, types = road.query(np.array([500.0, 500.0]), 10.0)
    assert points.shape == (0, 2, 2)


def test_empty_network_is_a_clear_error(tmp_path: Path):
    path = tmp_path / "empty.net.xml"
    path.write_text(EMPTY_NET)
    with pytest.raises(sumo.NetworkError, match="no lanes"):
        sumo.read_network(path, "empty")
    broken = tmp_path / "broken.net.xml"
    broken.write_text("<net><edge")
    with pytest.raises(sumo.NetworkError, match="broken"):
        sumo.read_network(broken, "broken")


# ----------------------------------------------------------------------------- planning


def test_plan_runs_splits_use_disjoint_seeds():
    plans = {split: sumo.plan_runs(split, 2500, seed=3, windows_per_run=400) for split in sumo.SPLITS}
    for split, runs in plans.items():
        assert sum(run.windows for run in runs) == 2500
        assert {run.network.name for run in runs} == {spec.name for spec in sumo.NETWORKS}
        assert all(run.split == split for run in runs)
    seeds = [run.seed for runs in plans.values() for run in runs]
    assert len(seeds) == len(set(seeds))
    assert sumo.plan_runs("train", 2500, seed=3, windows_per_run=400) == plans["train"]  # deterministic
    assert sumo.plan_runs("train", 2500, seed=4, windows_per_run=400)[0].seed != plans["train"][0].seed
    with pytest.raises(ValueError, match="seed"):
        sumo.run_seed(10**6, "train", 0)
    with pytest.raises(ValueError, match="split"):
        sumo.run_seed(0, "dev", 0)


# ----------------------------------------------------------------------------- failures


def test_failing_sumo_run_raises_with_stderr_and_network(tmp_path: Path):
    net = tmp_path / "bad.net.xml"
    net.write_text("this is not a network")
    with pytest.raises(sumo.SumoError, match=r"(?s)network 'badnet'.*exit status.*Error"):
        sumo.run_sumo(net, [], [], tmp_path / "fcd.parquet", duration=1.0, seed=0, name="badnet")


def test_failing_run_becomes_a_skip_in_batch():
    spec = sumo.NetworkSpec("missing", path="tools/no/such/network.net.xml")
    run = sumo.SimulationRun("train", 0, spec, seed=1, duration=30.0, windows=5)
    results = list(sumo.simulate_windows(run))
    assert len(results) == 1 and isinstance(results[0], Skip)
    assert "missing" in results[0].reason and results[0].item == run.name


# ----------------------------------------------------------------------------- simulation

SMALL_RILSA = dataclasses.replace(sumo.NETWORKS[-1], bicycle_period=5.0)
assert SMALL_RILSA.name == "rilsa"


def _small_run(seed: int) -> sumo.SimulationRun:
    return sumo.SimulationRun("train", 0, SMALL_RILSA, seed=seed, duration=50.0, windows=12, warmup=20.0)


def test_same_seed_same_windows():
    first = [w for w in sumo.simulate_windows(_small_run(7)) if not isinstance(w, Skip)]
    second = [w for w in sumo.simulate_windows(_small_run(7)) if not isinstance(w, Skip)]
    other = [w for w in sumo.simulate_windows(_small_run(8)) if not isinstance(w, Skip)]
    assert len(first) == 12 and len(second) == 12
    for a, b in zip(first, second):
        assert a.scenario_id == b.scenario_id
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.map_points, b.map_points)
        assert a.focal_index == b.focal_index
    assert [w.scenario_id for w in other] != [w.scenario_id for w in first]
    for window in first:
        window.validate()
        assert window.valid[window.ego_index].all()
        assert window.agent_type[window.ego_index] == AgentType.VEHICLE


@pytest.mark.slow
def test_generate_benchmark_end_to_end(tmp_path: Path):
    grid = sumo.NETWORKS[0]
    summaries = sumo.generate_benchmark(
        tmp_path, train_windows=40, val_windows=20, test_windows=20, seed=5, workers=2, progress=False,
        networks=(grid, SMALL_RILSA), windows_per_run=20,
    )  # fmt: skip
    assert set(summaries) == {"train", "val", "test"}
    ids: dict[str, set[str]] = {}
    seeds: dict[str, set[str]] = {}
    seen_types: set[int] = set()
    for split, summary in summaries.items():
        assert summary.count == {"train": 40, "val": 20, "test": 20}[split], summary.skipped
        cache = ScenarioCache(tmp_path / split)
        assert len(cache) == summary.count
        assert cache.history_steps == 20 and cache.future_steps == 30 and cache.time_step == pytest.approx(0.1)
        ids[split] = set()
        for index in range(len(cache)):
            row = cache[index]
            assert row["states"].shape == (cache.config.max_agents, 50, 7)
            assert row["map_points"].shape == (cache.config.max_polylines, cache.config.points_per_polyline, 2)
            ego = int(row["ego_index"])
            assert row["valid"][ego].all()
            assert row["valid"][int(row["focal_index"])].all()
            assert row["map_valid"].any()
            seen_types.update(int(t) for t in row["agent_type"][row["valid"].any(axis=1)])
            # velocities agree with the motion of the box centre (heading convention check)
            xy = np.asarray(row["states"][ego, :, :2], dtype=np.float64)
            speed_from_motion = np.diff(xy, axis=0) / cache.time_step
            error = np.linalg.norm(speed_from_motion - row["states"][ego, 1:, 3:5], axis=1)
            assert np.median(error) < 0.5
            ids[split].add(str(row["scenario_id"]))
        seeds[split] = {scenario_id.split("-")[2] for scenario_id in ids[split]}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        assert not ids[a] & ids[b]
        assert not seeds[a] & seeds[b]
    assert {int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)} <= seen_types

    again = sumo.generate_benchmark(  # a rerun resumes: every shard is already there
        tmp_path, train_windows=40, val_windows=20, test_windows=20, seed=5, workers=2, progress=False,
        networks=(grid, SMALL_RILSA), windows_per_run=20,
    )  # fmt: skip
    assert all(summary.resumed_shards == summary.shards for summary in again.values())


def test_rmp_data_sumo_command_end_to_end(tmp_path, capsys, monkeypatch):
    from rmp.cli import main
    from rmp.data.cache import ScenarioCache

    # a relative output folder, as the README's command gives it (the SUMO tools run in their own
    # working folder, so every path they are handed must be absolute)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sumo"
    argv = ["data", "sumo", "sumo", "--train-windows", "30", "--val-windows", "10", "--test-windows", "10",
            "--workers", "1", "--networks", "grid", "--max-agents", "12", "--no-progress"]
    assert main(argv) == 0
    for split, count in (("train", 30), ("val", 10), ("test", 10)):
        cache = ScenarioCache(out / split)
        assert len(cache) == count and cache.config.max_agents == 12
        assert cache.manifest["extra"]["networks"] == ["grid"]
    assert main(["data", "sumo", str(tmp_path / "x"), "--networks", "nowhere"]) == 1
    assert "unknown SUMO networks" in capsys.readouterr().err
