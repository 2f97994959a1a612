"""Benchmark versions of the SUMO benchmark: v1 unchanged, v2's drivers reach SUMO, its windows are 8 s."""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest

from rmp.data import sumo
from rmp.data.cache import CacheError, ScenarioCache, Skip
from rmp.data.sumo.episodes import _connect

RILSA = sumo.NETWORKS[-1]
assert RILSA.name == "rilsa"

TRIPS = """<routes>
    <trip id="veh0" type="car" depart="0.00" from="a" to="b"/>
    <trip id="veh1" type="truck" depart="1.00" from="a" to="b"/>
    <trip id="bike0" type="bike" depart="2.00" from="a" to="b"/>
</routes>
"""


def _classes_and_sizes():
    classes = {v.type_id: v.vclass for v in sumo.VEHICLE_TYPES.values()}
    sizes = {v.type_id: (v.length, v.width) for v in sumo.VEHICLE_TYPES.values()}
    return classes, sizes


def _attributes(lines: list[str]) -> dict[str, dict[str, str]]:
    types = [ElementTree.fromstring(line.strip()).attrib for line in lines]
    return {t["id"]: t for t in types}


def test_v1_runs_keep_the_text_that_names_their_cache_items():
    # a cache's plan digests the text of its work items: v1's must not change, or no older cache resumes
    run = sumo.plan_runs("train", 300, seed=1, networks=(RILSA,))[0]
    assert run.version is sumo.V1 and "version" not in str(run) and "BenchmarkVersion" not in str(run)
    assert run.duration == pytest.approx(60.0 + 60.0 + 50 * sumo.TIME_STEP)  # warm-up + starts + one v1 window
    longer = sumo.plan_runs("train", 300, seed=1, networks=(RILSA,), version="v2")[0]
    assert longer.version is sumo.V2 and longer.duration == pytest.approx(run.duration + 30 * sumo.TIME_STEP)
    assert (sumo.V1.history_steps, sumo.V1.future_steps) == (sumo.HISTORY_STEPS, sumo.FUTURE_STEPS) == (20, 30)
    assert (sumo.V2.history_steps, sumo.V2.future_steps) == (20, 60)
    with pytest.raises(ValueError, match="unknown SUMO benchmark version 'v9'"):
        sumo.benchmark_version("v9")


def test_assign_drivers_gives_every_trip_its_own_driver_within_the_spread(tmp_path: Path):
    trips = tmp_path / "t.trips.xml"
    trips.write_text(TRIPS)
    spread = sumo.DriverSpread()
    lines = sumo.assign_drivers(trips, spread, *_classes_and_sizes(), np.random.default_rng(3), sumo.TIME_STEP)
    rewritten = {t.get("id"): t.get("type") for t in ElementTree.parse(trips).getroot().findall("trip")}
    assert rewritten == {"veh0": "car.0", "veh1": "truck.1", "bike0": "bike.2"}
    drivers = _attributes(lines)
    assert set(drivers) == {"car.0", "truck.1", "bike.2"}
    car, truck, bike = drivers["car.0"], drivers["truck.1"], drivers["bike.2"]
    assert (car["vClass"], float(car["length"]), float(car["width"])) == ("passenger", 5.0, 1.8)
    assert (truck["vClass"], float(truck["length"])) == ("truck", 7.1)
    for driver in drivers.values():
        assert spread.sigma[0] <= float(driver["sigma"]) <= spread.sigma[1]
        assert spread.speed_factor_range[0] <= float(driver["speedFactor"]) <= spread.speed_factor_range[1]
        steps = float(driver["actionStepLength"]) / sumo.TIME_STEP
        assert steps == pytest.approx(round(steps)) and spread.action_steps[0] <= round(steps) <= spread.action_steps[1]
    assert spread.tau[0] <= float(car["tau"]) <= spread.tau[1]
    assert 1.3 * spread.accel_scale[0] <= float(truck["accel"]) <= 1.3 * spread.accel_scale[1]  # the truck's own class
    assert "tau" not in bike and "lcSpeedGain" not in bike  # bicycles: car following and speed only
    # the same seed gives the same drivers; another seed others
    trips.write_text(TRIPS)
    assert sumo.assign_drivers(trips, spread, *_classes_and_sizes(), np.random.default_rng(3), sumo.TIME_STEP) == lines
    trips.write_text(TRIPS)
    assert sumo.assign_drivers(trips, spread, *_classes_and_sizes(), np.random.default_rng(4), sumo.TIME_STEP) != lines


def test_assign_drivers_names_the_file_of_an_unknown_type(tmp_path: Path):
    trips = tmp_path / "bad.trips.xml"
    trips.write_text(TRIPS.replace('type="truck"', 'type="tram"'))
    with pytest.raises(ValueError, match=r"bad\.trips\.xml: trip 'veh1' has the type 'tram'"):
        sumo.assign_drivers(trips, sumo.DriverSpread(), *_classes_and_sizes(), np.random.default_rng(0), sumo.TIME_STEP)


def test_a_drivers_track_keeps_its_base_types_size_and_agent_type():
    assert sumo.base_type_id("truck.17") == "truck" and sumo.base_type_id("car") == "car"
    assert sumo.vehicle_type("truck.17") == sumo.VEHICLE_TYPES["truck"]
    assert sumo.vehicle_type("bike.3").agent_type == sumo.BICYCLE_TYPE.agent_type
    assert sumo.vehicle_type("unknown") == sumo.FALLBACK_TYPE
    tracks = sumo.tracks_from_rows(
        np.array(["a", "a", "b", "b"]), np.array([0, 1, 0, 1]), np.array([0.0, 1.0, 50.0, 51.0]), np.zeros(4),
        np.full(4, 90.0), np.full(4, 10.0), {"a": "truck.4", "b": "bike.9"},
    )  # fmt: skip
    assert tracks.states[0, sumo.traffic.LENGTH] == pytest.approx(7.1)
    assert tracks.states[2, sumo.traffic.LENGTH] == pytest.approx(1.6)
    assert list(tracks.agent_type) == [int(sumo.VEHICLE_TYPES["truck"].agent_type), int(sumo.BICYCLE_TYPE.agent_type)]


def test_sumo_drives_every_vehicle_with_its_own_drawn_parameters(tmp_path: Path):
    """The drivers file reaches SUMO: each vehicle's tau, imperfection, speed factor and action step
    as TraCI reads them are the ones drawn for it (and they differ between drivers)."""
    network = sumo.build_network(RILSA, 5, tmp_path)
    routes, types, additional = sumo.make_demand(RILSA, network, 5, 40.0, tmp_path, sumo.V2)
    assert [path.name for path in additional] == ["drivers.add.xml"]
    drivers = _attributes(additional[0].read_text().splitlines()[1:-1])
    assert all(types[agent] in drivers for agent in types if not agent.startswith("ped"))  # one driver per trip
    vtypes = tmp_path / "vtypes.add.xml"
    sumo.write_vtypes(vtypes)
    command = sumo.sumo_command(network, routes, [vtypes, *additional], tmp_path / "fcd.parquet", 40.0, 5)
    process, connection, _ = _connect(command, RILSA.name, tmp_path)
    checked: dict[str, tuple[float, ...]] = {}
    try:
        for _ in range(300):
            connection.simulationStep()
            for vehicle in connection.vehicle.getIDList():
                if vehicle in checked:
                    continue
                drawn = drivers[connection.vehicle.getTypeID(vehicle)]
                assert connection.vehicle.getTypeID(vehicle) == types[vehicle]
                read = (connection.vehicle.getImperfection(vehicle), connection.vehicle.getSpeedFactor(vehicle),
                        connection.vehicle.getActionStepLength(vehicle))  # fmt: skip
                expected = (float(drawn["sigma"]), float(drawn["speedFactor"]), float(drawn["actionStepLength"]))
                if "tau" in drawn:
                    read += (connection.vehicle.getTau(vehicle), connection.vehicle.getMinGap(vehicle))
                    expected += (float(drawn["tau"]), float(drawn["minGap"]))
                assert read == pytest.approx(expected, abs=1e-6), vehicle
                checked[vehicle] = read
    finally:
        connection.close()
        process.wait()
    assert len(checked) >= 10
    taus = {values[3] for values in checked.values() if len(values) > 3}
    assert len(taus) >= 0.9 * len([v for v in checked.values() if len(v) > 3])  # a driver each, not a few profiles


def test_v2_windows_hold_2_s_of_history_and_6_s_of_future():
    run = sumo.SimulationRun("train", 0, dataclasses.replace(RILSA, bicycle_period=5.0), seed=7, duration=50.0, windows=8,
                             warmup=20.0, version=sumo.V2)  # fmt: skip
    windows = [w for w in sumo.simulate_windows(run) if not isinstance(w, Skip)]
    assert len(windows) == 8
    for window in windows:
        window.validate()
        assert (window.history_steps, window.future_steps) == (20, 60) and window.states.shape[1] == 80
        assert window.valid[window.ego_index].all()
        # a scored agent is seen at the last history step and over all 6 s of the future
        scored = np.flatnonzero(window.scored)
        assert window.valid[scored, 19].all() and window.valid[scored, 20:].all()


def test_rmp_data_sumo_benchmark_v2_writes_its_own_cache_and_never_resumes_a_v1_folder(tmp_path: Path):
    from rmp.cli import main

    out = tmp_path / "sumo_v2"
    argv = ["data", "sumo", str(out), "--benchmark", "v2", "--train-windows", "12", "--val-windows", "0",
            "--test-windows", "0", "--workers", "1", "--networks", "rilsa", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    cache = ScenarioCache(out / "train")
    assert len(cache) == 12 and (cache.history_steps, cache.future_steps) == (20, 60)
    assert cache.manifest["extra"]["benchmark"] == "v2"
    assert cache[0]["states"].shape[1] == 80
    with pytest.raises(CacheError, match="different plan"):  # a v1 call into the v2 folder is refused
        sumo.generate_benchmark(out, train_windows=12, val_windows=0, test_windows=0, workers=1, progress=False,
                                networks=(RILSA,))  # fmt: skip


def test_future_seconds_replaces_the_versions_horizon():
    from rmp.data.sumo.windows import chosen_version

    assert chosen_version("v2") is sumo.V2
    shorter = chosen_version("v2", 3.0)
    assert (shorter.future_steps, shorter.history_steps, shorter.drivers) == (30, 20, sumo.V2.drivers)
    assert shorter != sumo.V2 and shorter != sumo.V1  # a cache of it names its version and has its own horizon
    with pytest.raises(ValueError, match="positive multiple of 0.1 s, got 0.25"):
        chosen_version("v1", 0.25)
