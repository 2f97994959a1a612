"""Occlusion on INTERACTION v1.2 multi-agent, end to end through the ``rmp`` commands: files in the
release's on-disk layout -> ``rmp data convert`` / ``rmp data split`` -> ``rmp label-occlusion`` (a
random observer per case: drone data have no recording vehicle) -> ``rmp train`` under the occlusion
task -> ``rmp evaluate --task occlusion``, as docs/experiments.md tells a user to run it.

Every case holds two lines of three cars, one eastbound and one westbound 20 m to the north. In each
line only the rear car is valid over the whole window, so it is the only vehicle a random observer
can be drawn from; its middle car enters at frame 5, and from then on hides the front car (8 m
further ahead, in the same lane) from the rear one. Whichever line the observer is drawn from, the
front car of its line is visible at frames 2-4 and occluded at frames 5-10, so every case has an
occluded agent with a shown history cell and a future. Around them: a pedestrian with a short track,
a cyclist (a fast ``pedestrian/bicycle``), a car seen only in the future or only in the history,
ten-digit track ids, and two scenarios, one map as ``.osm_xy`` only, the other as the release's
``.osm_xy`` + ``.osm`` pair.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "readers"))
import reader_fixtures as F  # noqa: E402

from rmp.cli import main  # noqa: E402
from rmp.data.cache import ScenarioCache  # noqa: E402
from rmp.scenario import AgentType, Visibility  # noqa: E402

# scenario -> where its lines of cars start (metres, the frame of its map)
SCENARIOS = {"DR_USA_Intersection_EP0": (1000.0, 980.0), "DR_CHN_Merging_ZS0": (1000.0, 998.0)}
CASES = {"train": 4, "val": 3}  # per scenario and split
HISTORY = 10
MAX_AGENTS = 12  # data.max_agents of the tiny run (every fixture case holds 9 agents)
# roles by the last two digits of a car's track id (case * 100 + role)
EAST_REAR, EAST_MIDDLE, EAST_FRONT, WEST_REAR, WEST_MIDDLE, WEST_FRONT = 1, 2, 3, 4, 5, 6
FRONT_OF = {EAST_REAR: EAST_FRONT, WEST_REAR: WEST_FRONT}

TINY = [
    "model.hidden_dim=32", "model.num_heads=4", "model.feedforward_dim=64", "model.dropout=0.0",
    "model.num_encoder_blocks=1", "model.num_decoder_blocks=1", "model.temporal_layers=1",
    f"data.max_agents={MAX_AGENTS}", "data.max_polylines=16", "data.batch_size=4", "data.eval_batch_size=8",
    "data.workers=0", "trainer.max_steps=2", "trainer.limit_val_batches=1", "trainer.logger=none",
    "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "trainer.log_every_n_steps=1",
    "optim.milestones=[1]",
]


def case_tracks(scenario: str):
    """``tracks_of`` for ``reader_fixtures.write_interaction_csv``: the tracks of one case of ``scenario``."""
    x0, y0 = SCENARIOS[scenario]

    def tracks(case: int) -> list[F.Track]:
        speed = 4.0 + 0.5 * case  # m/s: every case moves differently
        east, west = x0 - 30.0 + 2.0 * case, x0 + 30.0 - case

        def car(role: int) -> str:
            return str(100 * case + role)

        out = [
            F.Track(car(EAST_REAR), "car", (east, y0), (speed, 0.0)),  # frames 1-40: an observer candidate
            F.Track(car(EAST_MIDDLE), "car", (east + 8.0, y0), (speed, 0.0), first=4),  # enters at frame 5
            F.Track(car(EAST_FRONT), "car", (east + 16.0, y0), (speed, 0.0), first=1),  # frames 2-40
            F.Track(car(WEST_REAR), "car", (west, y0 + 20.0), (-speed, 0.0)),
            F.Track(car(WEST_MIDDLE), "car", (west - 8.0, y0 + 20.0), (-speed, 0.0), first=4),
            F.Track(car(WEST_FRONT), "car", (west - 16.0, y0 + 20.0), (-speed, 0.0), first=1),
            # no psi_rad, length or width in the files; 0.8 m/s: a pedestrian, 5.5 m/s: a cyclist
            F.Track(str(9_876_543_210 + case), "pedestrian/bicycle", (x0 - 5.0, y0 + 8.0), (0.8, 0.6), first=2, last=20 + case),
            F.Track(str(9_876_543_300 + case), "pedestrian/bicycle", (x0 + 10.0, y0 + 12.0), (0.0, 5.5)),
        ]
        if case % 2:
            out.append(F.Track(car(7), "car", (x0 + 40.0, y0 + 10.0), (-6.0, 0.0), first=15))  # future only
        else:
            out.append(F.Track(car(8), "car", (x0 - 40.0, y0 + 10.0), (6.0, 0.0), last=6))  # history only
        return out

    return tracks


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    """A small INTERACTION v1.2 multi-agent release: ``train/<S>_train.csv``, ``val/<S>_val.csv``, ``maps/``."""
    root = tmp_path_factory.mktemp("interaction")
    for scenario in SCENARIOS:
        F.write_interaction_csv(root / "train" / f"{scenario}_train.csv", CASES["train"], tracks_of=case_tracks(scenario))
        F.write_interaction_csv(root / "val" / f"{scenario}_val.csv", CASES["val"], tracks_of=case_tracks(scenario))
    F.write_interaction_map(root / "maps" / "DR_USA_Intersection_EP0.osm_xy")
    F.write_interaction_map_pair(root / "maps", "DR_CHN_Merging_ZS0")
    return root


def printed_json(text: str) -> dict:
    """The JSON object a command printed first (what follows it is prose)."""
    value, _ = json.JSONDecoder().raw_decode(text[text.index("{"):])
    return value


def label(cache: Path, capsys, *options: str) -> dict:
    """``rmp label-occlusion CACHE OPTIONS``: its printed summary, with the explaining line."""
    capsys.readouterr()
    assert main(["label-occlusion", str(cache), *options]) == 0
    out = capsys.readouterr().out
    summary = printed_json(out)
    summary["explained"] = out.strip().splitlines()[-1]
    return summary


def labels(cache: Path) -> tuple[np.ndarray, np.ndarray]:
    """(visibility [S, A, T], occlusion_ego [S]) of a cache, read into memory (a new labelling replaces the files)."""
    opened = ScenarioCache(cache)
    rows = [opened[i] for i in range(len(opened))]
    return np.stack([np.array(r["visibility"]) for r in rows]), np.array([int(r["occlusion_ego"]) for r in rows])


def check_observers(cache: Path) -> list[int]:
    """Each case's observer is one of the two rear cars (the only vehicles valid throughout) and the
    front car of its line is visible until its middle car enters, occluded after. Returns the roles."""
    opened = ScenarioCache(cache)
    roles = []
    for index in range(len(opened)):
        row = opened[index]
        observer = int(row["occlusion_ego"])
        assert row["valid"][observer].all() and row["agent_type"][observer] == AgentType.VEHICLE
        role = int(row["track_ids"][observer]) % 100
        assert role in FRONT_OF, (str(row["scenario_id"]), str(row["track_ids"][observer]))
        ids = [str(t) for t in row["track_ids"]]
        front = ids.index(str(int(row["track_ids"][observer]) - role + FRONT_OF[role]))
        history = row["visibility"][front, :HISTORY]
        assert (history[1:4] == Visibility.VISIBLE).all() and (history[4:] == Visibility.OCCLUDED).all(), history
        assert (row["visibility"][observer][row["valid"][observer]] == Visibility.VISIBLE).all()
        roles.append(role)
    return roles


def test_label_occlusion_draws_a_random_observer_per_case(release, tmp_path, capsys):
    cache = tmp_path / "train"
    assert main(["data", "convert", "interaction", str(release), str(cache), "--split", "train", "--strict"]) == 0
    # auto: INTERACTION has no recording vehicle, so the observer is a random vehicle valid throughout
    summary = label(cache, capsys, "--seed", "0")
    assert summary["observer"] == "random" and "random vehicle" in summary["explained"]
    assert summary["scenarios"] == 2 * CASES["train"] and summary["fallback_egos"] == 0 and summary["occluded"] > 0
    roles = check_observers(cache)
    assert set(roles) == {EAST_REAR, WEST_REAR}  # cases differ in whose view they take
    visibility, observers = labels(cache)
    assert len(set(observers.tolist())) > 1 and (observers != 0).any()  # row 0: the cache's ego (the focal agent)
    # the same seed again: the same observers and labels
    assert label(cache, capsys, "--observer", "random", "--seed", "0")["observer"] == "random"
    again, again_observers = labels(cache)
    np.testing.assert_array_equal(again_observers, observers)
    np.testing.assert_array_equal(again, visibility)
    # another seed draws again
    label(cache, capsys, "--observer", "random", "--seed", "1")
    check_observers(cache)
    assert (labels(cache)[1] != observers).any()


def test_occlusion_pipeline_from_release_files_to_occluded_agent_metrics(release, tmp_path, capsys):
    data = tmp_path / "data"
    # the release's test_multi-agent files hold no future: val is converted and cut into val / test
    assert main(["data", "convert", "interaction", str(release), str(data / "train"), "--split", "train", "--strict"]) == 0
    assert main(["data", "convert", "interaction", str(release), str(data / "val_all"), "--split", "val", "--strict"]) == 0
    assert main(["data", "split", str(data / "val_all"), str(data), "--fractions", "0.5", "0.5", "--names", "val", "test"]) == 0
    for split in ("train", "val", "test"):
        summary = label(data / split, capsys, "--observer", "random", "--seed", "0")
        assert summary["observer"] == "random" and summary["fallback_egos"] == 0 and summary["occluded"] > 0
        check_observers(data / split)

    run = tmp_path / "run"
    assert main(["train", "--config", "interaction/autobot_joint/scratch.yaml", "mask.task=occlusion",
                 f"data.root={data}", f"run_dir={run}", *TINY]) == 0
    checkpoint = run / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()

    out = tmp_path / "occlusion.json"
    capsys.readouterr()
    assert main(["evaluate", str(checkpoint), "--data", str(data), "--split", "test", "--task", "occlusion",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "occluded agents" in printed and "all agents" in printed
    results = json.loads(out.read_text())
    assert results["task"] == "occlusion" and results["split"] == "test" and results["model"] == "autobot_joint"
    occluded, everyone, scored = results["metrics_occluded_agents"], results["metrics_all_agents"], results["metrics"]
    for metrics in (occluded, everyone, scored):
        assert all(math.isfinite(value) for value in metrics.values()), metrics
        assert metrics["nonfinite"] == 0

    # the same sets counted from the cache's own arrays: an agent counts where the occlusion mask
    # leaves it a shown history cell (valid, neither OCCLUDED nor OUT_OF_VIEW) and it has a future
    # cell; the occluded set also needs an OCCLUDED history cell
    cache = ScenarioCache(data / "test")
    rows = [cache[i] for i in range(len(cache))]
    valid = np.stack([r["valid"][:MAX_AGENTS] for r in rows])  # [S, N, T]
    visibility = np.stack([r["visibility"][:MAX_AGENTS] for r in rows])  # [S, N, T]
    benchmark = np.stack([r["scored"][:MAX_AGENTS] for r in rows])  # [S, N]
    history = visibility[:, :, :HISTORY]
    shown = valid[:, :, :HISTORY] & (history != Visibility.OCCLUDED) & (history != Visibility.OUT_OF_VIEW)
    has_future = valid[:, :, HISTORY:].any(axis=-1) & shown.any(axis=-1)
    hidden_once = has_future & (history == Visibility.OCCLUDED).any(axis=-1)
    assert occluded["num_agents"] == int(hidden_once.sum()) > 0
    assert occluded["num_scenarios"] == int(hidden_once.any(axis=1).sum()) == len(cache)
    assert everyone["num_agents"] == int(has_future.sum()) > occluded["num_agents"]
    assert scored["num_agents"] == int((has_future & benchmark).sum())
    # the benchmark's own agents (cars valid at frames 10 and 40) are among the occluded ones
    assert (hidden_once & benchmark).sum() >= len(cache)
