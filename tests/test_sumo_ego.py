"""SUMO ego policies: interacting egos lead or cross a scored agent, scripted episodes make their
futures depart from constant velocity, ``random`` stays the benchmark it was, and ``--ego``."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rmp.data import sumo
from rmp.data.cache import ScenarioCache, Skip
from rmp.scenario import HEADING, LENGTH, X, Y, PolylineType, wrap_angle

CAR_LENGTH = sumo.SUMO_DEFAULT_SIZES["passenger"][0]


# ----------------------------------------------------------------------------- hand-made traffic


def _hand_simulation(agents: dict[str, tuple[str, float, float, float, float, float]], steps: int = 60,
                     episodes: tuple[sumo.Episode, ...] = ()) -> sumo.Simulation:  # fmt: skip
    """Cars driving straight at constant speed for ``steps`` steps from time 0.

    ``agents``: SUMO id -> (lane, front x, front y at time 0, navigational angle in degrees, speed in
    m/s, lane position of the front at time 0); the lane position grows with the distance driven."""
    ids, step_of, xs, ys, angles, speeds, lanes, positions = [], [], [], [], [], [], [], []
    lane_names = sorted({lane for lane, *_ in agents.values()})
    for agent, (lane, x, y, angle, speed, position) in agents.items():
        heading = math.radians(90.0 - angle)
        for step in range(steps):
            travelled = speed * step * sumo.TIME_STEP
            ids.append(agent)
            step_of.append(step)
            xs.append(x + travelled * math.cos(heading))
            ys.append(y + travelled * math.sin(heading))
            angles.append(angle)
            speeds.append(speed)
            lanes.append(lane_names.index(lane))
            positions.append(position + travelled)
    tracks = sumo.tracks_from_rows(np.array(ids), np.array(step_of), np.array(xs), np.array(ys), np.array(angles),
                                   np.array(speeds), {agent: "car" for agent in agents}, lane=np.array(lanes),
                                   lane_names=np.array(lane_names), lane_position=np.array(positions))  # fmt: skip
    road = sumo.RoadMap.from_polylines("hand", [np.array([[-200.0, 0.0], [200.0, 0.0]])], [int(PolylineType.LANE_CENTERLINE)])
    run = sumo.SimulationRun("test", 0, sumo.NetworkSpec("hand"), seed=1, duration=steps * sumo.TIME_STEP, windows=100, warmup=0.0)
    return sumo.Simulation(run, tracks, road, episodes)


# Eastward on lane E_0 at 5 m/s (lane position = x + 100): the ego "lead"; "follow" 10 m behind its
# rear bumper; "far" 35 m behind the rear of "follow"; "beside" on the neighbouring lane E_1, 3.2 m to the left.
ROAD = {
    "lead": ("E_0", 40.0, 0.0, 90.0, 5.0, 140.0),
    "follow": ("E_0", 25.0, 0.0, 90.0, 5.0, 125.0),
    "far": ("E_0", -15.0, 0.0, 90.0, 5.0, 85.0),
    "beside": ("E_1", 30.0, 3.2, 90.0, 5.0, 130.0),
}


def _ego_frame(states: np.ndarray, ego: int, agent: int, step: int) -> tuple[float, float]:
    """(longitudinal, lateral) metres of ``agent``'s box centre in the ego's frame at ``step``."""
    heading = float(states[ego, step, HEADING])
    dx, dy = (states[agent, step, [X, Y]] - states[ego, step, [X, Y]]).astype(np.float64)
    return dx * math.cos(heading) + dy * math.sin(heading), -dx * math.sin(heading) + dy * math.cos(heading)


def _paths_meet(states: np.ndarray, valid: np.ndarray, ego: int, agent: int, history: int, metres: float) -> bool:
    """Brute force: do the two future paths come within ``metres`` at any pair of future steps?"""
    steps = range(history, states.shape[1])
    if not (valid[ego, history:].all() and valid[agent, history:].all()):
        return False
    return any(np.hypot(*(states[ego, i, [X, Y]] - states[agent, j, [X, Y]])) <= metres for i in steps for j in steps)


def test_in_lane_followers_hand_checked():
    simulation = _hand_simulation(ROAD)
    tracks = simulation.tracks
    index = {str(name): k for k, name in enumerate(tracks.ids)}
    agents = np.array([index[name] for name in ("follow", "far", "beside", "lead")])
    follows = sumo.in_lane_followers(tracks, agents, index["lead"], step=19)
    # follow: 10 m from its front to the ego's rear; far: 50 m; beside: another lane; the ego itself: no
    np.testing.assert_array_equal(follows, [True, False, False, False])
    # behind "follow", "far" is 35 m back; the car ahead of it does not follow it
    assert not sumo.in_lane_followers(tracks, agents, index["follow"], step=19).any()


def test_interacting_policy_picks_the_leader_in_a_hand_made_case():
    brake = sumo.Episode("lead", "brake", start=25, end=40)  # in the future of the window at step 0 only
    simulation = _hand_simulation(ROAD, episodes=(brake,))
    windows = [w for w in sumo.cut_windows(simulation, "interacting") if not isinstance(w, Skip)]
    # candidates: 4 cars x starts 0 and 10; only "lead" has a follower in lane within 30 m, and no
    # path crosses another (the others follow someone or drive beside)
    assert [w.track_ids[w.ego_index] for w in windows] == ["lead", "lead"]
    assert [w.metadata["ego_rule"] for w in windows] == ["leader", "leader"]
    assert [w.metadata["ego_episode"] for w in windows] == ["brake", None]
    for window in windows:
        follower = int(np.flatnonzero(window.track_ids == "follow")[0])
        np.testing.assert_array_equal(window.metadata["follows_ego"], window.track_ids == "follow")
        assert window.scored[follower] and window.track_ids[window.focal_index] == "follow"  # the focal is the one it constrains
        # from the stored tracks: behind the ego in its lane, 10 m bumper to bumper (15 m centre to centre)
        longitudinal, lateral = _ego_frame(window.states, window.ego_index, follower, sumo.HISTORY_STEPS - 1)
        assert longitudinal == pytest.approx(-(10.0 + CAR_LENGTH), abs=1e-3) and abs(lateral) < 1e-3
    random = [w for w in sumo.cut_windows(simulation) if not isinstance(w, Skip)]
    assert len(random) == 8 and {w.metadata["ego_rule"] for w in random} == {"random"}


def test_interacting_policy_picks_a_crossing_in_a_hand_made_case():
    # "east" drives along y = 0; "north" drives up x = 60 and passes where "east" passed half a second earlier
    simulation = _hand_simulation({"east": ("E_0", 40.0, 0.0, 90.0, 5.0, 140.0), "north": ("N_0", 60.0, -24.0, 0.0, 6.0, 76.0)})
    index = {str(name): k for k, name in enumerate(simulation.tracks.ids)}
    assert sumo.interacting_rule(simulation, 0, index["east"]) == "crossing"
    window = sumo.make_window(simulation, 0, index["east"], np.random.default_rng(0), rule="crossing")
    north = int(np.flatnonzero(window.track_ids == "north")[0])
    assert window.scored[north] and not window.metadata["follows_ego"].any()
    assert _paths_meet(window.states, window.valid, window.ego_index, north, sumo.HISTORY_STEPS, sumo.CROSSING_DISTANCE)
    # the same pair of paths 10 m apart never meets: no interacting ego
    apart = _hand_simulation({"east": ("E_0", 40.0, 0.0, 90.0, 5.0, 140.0), "north": ("N_0", 100.0, -24.0, 0.0, 6.0, 76.0)})
    assert sumo.interacting_rule(apart, 0, 0) is None and sumo.interacting_rule(apart, 0, 1) is None


def test_path_crossers_same_way_counts_only_behind():
    # ego east at 5 m/s from x = 0; "ahead" on its path 10 m in front (the ego follows it: no);
    # "behind" 10 m back (reaches the ego's path after it: yes); "side" 3.2 m to the left (never within 2 m)
    steps, history = 50, sumo.HISTORY_STEPS
    time = np.arange(steps) * sumo.TIME_STEP
    states = np.zeros((4, steps, 7), np.float32)
    for agent, (x0, y0) in enumerate([(0.0, 0.0), (10.0, 0.0), (-10.0, 0.0), (0.0, 3.2)]):
        states[agent, :, X], states[agent, :, Y], states[agent, :, LENGTH] = x0 + 5.0 * time, y0, CAR_LENGTH
    valid = np.ones((4, steps), bool)
    np.testing.assert_array_equal(sumo.path_crossers(states, valid, 0, history), [False, False, True, False])
    valid[2, -1] = False  # an agent not valid over the whole future cannot be scored, nor cross
    assert not sumo.path_crossers(states, valid, 0, history)[2]


# ----------------------------------------------------------------------------- a tiny simulation

TINY_RUN = sumo.SimulationRun("test", 0, sumo.NETWORKS[0], seed=11, duration=45.0, windows=16, warmup=20.0)


@pytest.fixture(scope="module")
def tiny_windows() -> dict[str, list]:
    """The windows of one tiny grid run under each ego policy (about 2 s each)."""
    return {ego: [w for w in sumo.simulate_windows(TINY_RUN, ego=ego) if not isinstance(w, Skip)] for ego in sumo.EGO_POLICIES}


def test_interacting_egos_lead_or_cross_a_scored_agent_in_simulation(tiny_windows):
    windows = tiny_windows["interacting"]
    assert len(windows) == TINY_RUN.windows
    checked = 0
    for window in windows:
        window.validate()
        ego, last = window.ego_index, sumo.HISTORY_STEPS - 1
        others = window.scored & (np.arange(window.num_agents) != ego)
        rule = window.metadata["ego_rule"]
        assert rule in ("leader", "crossing")
        if rule == "leader":
            followers = np.flatnonzero(window.metadata["follows_ego"] & others)
            assert len(followers)
            for follower in followers:  # on a straight stretch, the stored positions show it too
                ego_state, follower_state = window.states[ego, last], window.states[follower, last]
                if abs(float(wrap_angle(ego_state[HEADING] - follower_state[HEADING]))) < math.radians(3):
                    longitudinal, lateral = _ego_frame(window.states, ego, follower, last)
                    centres = (ego_state[LENGTH] + follower_state[LENGTH]) / 2  # from the bumper gap to the centres
                    assert -(sumo.FOLLOW_DISTANCE + centres + 0.1) < longitudinal < 0
                    assert abs(lateral) < sumo.DEFAULT_LANE_WIDTH / 2
                    checked += 1
        else:
            assert any(_paths_meet(window.states, window.valid, ego, int(agent), sumo.HISTORY_STEPS, sumo.CROSSING_DISTANCE)
                       for agent in np.flatnonzero(others))  # fmt: skip
    assert checked > 0


def test_scripted_episodes_make_the_ego_deviate_from_constant_velocity(tiny_windows):
    def deviations(windows):
        return np.array([sumo.constant_velocity_error(w.states, w.ego_index, sumo.HISTORY_STEPS, sumo.TIME_STEP) for w in windows])

    random, interacting = deviations(tiny_windows["random"]), deviations(tiny_windows["interacting"])
    assert np.median(interacting) > max(1.0, 3 * np.median(random))
    assert (interacting > 1.0).mean() > (random > 1.0).mean()
    kinds = [w.metadata["ego_episode"] for w in tiny_windows["interacting"]]
    assert sum(kind is not None for kind in kinds) >= len(kinds) // 2 and set(kinds) <= set(sumo.EPISODE_KINDS) | {None}
    assert all(w.metadata["ego_episode"] is None and w.metadata["ego_rule"] == "random" for w in tiny_windows["random"])


def test_interacting_windows_are_deterministic(tiny_windows):
    again = [w for w in sumo.simulate_windows(TINY_RUN, ego="interacting") if not isinstance(w, Skip)]
    first = tiny_windows["interacting"]
    assert [w.scenario_id for w in again] == [w.scenario_id for w in first]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.metadata["follows_ego"], b.metadata["follows_ego"])
        for key in ("ego_rule", "ego_episode"):
            assert a.metadata[key] == b.metadata[key]
        assert a.focal_index == b.focal_index


# ----------------------------------------------------------------------------- random unchanged

# The shard arrays of this tiny benchmark as the code before the ego policies wrote them (eclipse-sumo
# 1.29.0), and the digest of its plan's items (a changed run description would stop old caches resuming).
RANDOM_SHARDS_SHA256 = "7b839b0a964f622b79b2085431fd5c81660c14026c12809c01d21cf77d0dbaa9"
RANDOM_ITEMS_DIGEST = "b742257b13bf9038"


@pytest.mark.skipif(importlib.metadata.version("eclipse-sumo") != "1.29.0", reason="digest recorded with eclipse-sumo 1.29.0")
def test_random_policy_writes_the_benchmark_it_always_wrote(tmp_path: Path):
    sumo.generate_benchmark(tmp_path, train_windows=0, val_windows=0, test_windows=8, seed=5, workers=1, progress=False,
                            networks=(sumo.NETWORKS[0],), windows_per_run=8)  # fmt: skip
    digest = hashlib.sha256()
    for path in sorted((tmp_path / "test").glob("shard_00000/*.npy")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    assert digest.hexdigest() == RANDOM_SHARDS_SHA256
    plan = json.loads((tmp_path / "test" / "plan.json").read_text())
    assert plan["items_digest"] == RANDOM_ITEMS_DIGEST and "ego" not in plan["extra"]


# ----------------------------------------------------------------------------- the flag


def test_rmp_data_sumo_ego_flag(tmp_path: Path, capsys):
    from rmp.cli import main

    out = tmp_path / "sumo"
    argv = ["data", "sumo", str(out), "--train-windows", "0", "--val-windows", "0", "--test-windows", "4",
            "--workers", "1", "--networks", "rilsa", "--no-progress", "--ego", "interacting"]  # fmt: skip
    assert main(argv) == 0
    cache = ScenarioCache(out / "test")
    assert len(cache) == 4 and cache.manifest["extra"]["ego"] == "interacting"
    assert all(cache[index]["valid"][int(cache[index]["ego_index"])].all() for index in range(len(cache)))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(["data", "sumo", str(tmp_path / "bad"), "--ego", "nearest"])
    assert exit_info.value.code == 2
    assert "--ego" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_bad_ego_policy_is_a_clear_error(tmp_path: Path):
    with pytest.raises(ValueError, match=r"unknown ego policy 'nearest'; expected one of random, interacting"):
        sumo.generate_benchmark(tmp_path / "x", ego="nearest", progress=False)
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="unknown ego policy"):
        list(sumo.simulate_windows(TINY_RUN, ego="Interacting"))
    with pytest.raises(ValueError, match="episode rate"):
        sumo.EpisodeScript(rate=-1.0)
    with pytest.raises(ValueError, match="lane_position go together"):
        sumo.tracks_from_rows(np.array(["a"]), np.array([0]), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), {},
                              lane=np.zeros(1, int), lane_names=np.array(["E_0"]))  # fmt: skip


def test_the_map_free_follower_rule_agrees_with_the_simulator_lanes(tiny_windows):
    """``geometric_followers`` (the real datasets' followers, from boxes alone) against SUMO's lane-based
    ``follows_ego`` on simulated windows (on the 3,000 test windows of data/sumo-interacting: precision
    0.92, recall 0.95, ``benchmarks/follower_rule.py``)."""
    import torch

    from rmp.evaluation.conditional import geometric_followers

    labelled = ruled = both = 0
    for window in tiny_windows["interacting"]:
        last = sumo.HISTORY_STEPS - 1
        rule = geometric_followers(torch.from_numpy(window.states[None]).float(), torch.from_numpy(window.valid[None]),
                                   torch.from_numpy(window.agent_type[None].astype(np.int64)), torch.tensor([window.ego_index]),
                                   torch.tensor([sumo.HISTORY_STEPS]))[0].numpy()
        seen = window.valid[:, last] & (np.arange(window.num_agents) != window.ego_index)
        truth = window.metadata["follows_ego"] & seen
        labelled, ruled, both = labelled + truth.sum(), ruled + (rule & seen).sum(), both + (truth & rule).sum()
    assert labelled >= 5
    assert both / ruled >= 0.8 and both / labelled >= 0.8
