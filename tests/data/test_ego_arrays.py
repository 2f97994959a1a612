"""Who a SUMO ego constrains, stored at conversion (``EGO_ARRAYS``: ``ego_rule``, ``ego_episode``,
``follows_ego``) and handed to batches; a random cache has none, and a re-labelling keeps them."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rmp.data import sumo
from rmp.data.cache import (
    EGO_ARRAYS,
    CacheConfig,
    CacheError,
    ScenarioCache,
    Skip,
    encode,
    replace_shard_arrays,
    validate_manifest,
    verify_cache,
)
from rmp.data.loader import ScenarioDataset
from rmp.data.synthetic import random_scenario

RILSA = next(spec for spec in sumo.NETWORKS if spec.name == "rilsa")
WINDOWS = 4  # as tests/test_sumo_ego.py's flag test: one short run, about 2 s


def _convert(out: Path, ego: str, windows: int = WINDOWS) -> Path:
    from rmp.cli import main

    argv = ["data", "sumo", str(out), "--train-windows", "0", "--val-windows", "0", "--test-windows", str(windows),
            "--workers", "1", "--networks", RILSA.name, "--no-progress", "--ego", ego]  # fmt: skip
    assert main(argv) == 0
    return out / "test"


@pytest.fixture(scope="module")
def interacting(tmp_path_factory) -> tuple[Path, dict[str, sumo.Scenario]]:
    """An ``--ego interacting`` cache and its windows as the simulation made them (simulated again:
    the same seed gives the same windows), by scenario id."""
    folder = _convert(tmp_path_factory.mktemp("ego") / "sumo", "interacting")
    runs = sumo.plan_runs("test", WINDOWS, 0, (RILSA,))
    windows = [w for run in runs for w in sumo.simulate_windows(run, ego="interacting") if not isinstance(w, Skip)]
    return folder, {str(w.scenario_id): w for w in windows}


def _ego_files(folder: Path) -> dict[str, str]:
    return {f"{shard.name}/{path.name}": hashlib.sha256(path.read_bytes()).hexdigest()
            for shard in sorted(folder.glob("shard_*")) for name in EGO_ARRAYS for path in [shard / f"{name}.npy"]}  # fmt: skip


def test_encode_reorders_follows_ego_like_scored():
    scenario = random_scenario(3, num_agents=12, history_steps=6, future_steps=8, num_polylines=5, points=4)
    scored = np.random.default_rng(0).random(scenario.num_agents) < 0.5
    scenario = dataclasses.replace(scenario, scored=scored,
                                   metadata={"ego_rule": "crossing", "ego_episode": "stop", "follows_ego": scored.copy()})
    row = encode(scenario, CacheConfig(max_agents=16, max_polylines=4, points_per_polyline=4), 14)
    np.testing.assert_array_equal(row["follows_ego"], row["scored"])  # same rows; padding False
    assert row["follows_ego"].dtype == bool and row["follows_ego"].shape == (16,) and row["follows_ego"].sum() == scored.sum()
    assert row["ego_rule"] == sumo.EGO_RULES.index("crossing") and row["ego_episode"] == sumo.EPISODE_KINDS.index("stop")
    assert row["ego_rule"].dtype == np.int8 and row["ego_episode"].dtype == np.int8
    cut = encode(scenario, CacheConfig(max_agents=5, max_polylines=4, points_per_polyline=4), 14)  # nearest 5 only
    np.testing.assert_array_equal(cut["follows_ego"], cut["scored"])
    none = encode(dataclasses.replace(scenario, metadata={**scenario.metadata, "ego_episode": None}), CacheConfig(), 14)
    assert none["ego_episode"] == -1
    # a random ego stores nothing (the random benchmark stays what it was); no metadata, nothing either
    for metadata in ({"ego_rule": "random", "ego_episode": None, "follows_ego": scored}, {}):
        assert not set(EGO_ARRAYS) & set(encode(dataclasses.replace(scenario, metadata=metadata), CacheConfig(), 14))
    with pytest.raises(ValueError, match="follows_ego bool \\(3,\\)"):
        encode(dataclasses.replace(scenario, metadata={**scenario.metadata, "follows_ego": scored[:3]}), CacheConfig(), 14)
    with pytest.raises(ValueError, match="ego_rule 'nearest'"):
        encode(dataclasses.replace(scenario, metadata={**scenario.metadata, "ego_rule": "nearest"}), CacheConfig(), 14)


def test_interacting_cache_stores_who_the_ego_constrains(interacting):
    folder, windows = interacting
    assert verify_cache(folder) == []
    cache = ScenarioCache(folder)
    assert set(EGO_ARRAYS) <= set(cache.arrays) and len(cache) == WINDOWS
    assert set(windows) == {str(cache[i]["scenario_id"]) for i in range(len(cache))}
    rules = []
    for index in range(len(cache)):
        row = cache[index]
        window = windows[str(row["scenario_id"])]
        # the cache keeps the ids: each stored agent row maps back to its agent in the window
        kept = [str(tid) for tid in row["track_ids"] if str(tid)]
        agent = {str(tid): k for k, tid in enumerate(window.track_ids)}
        expected = np.zeros(cache.config.max_agents, bool)
        expected[: len(kept)] = np.asarray(window.metadata["follows_ego"])[[agent[tid] for tid in kept]]
        np.testing.assert_array_equal(row["follows_ego"], expected)
        assert row["follows_ego"].any()  # leader windows: some follower (the focal, row 0) is stored
        rules.append(sumo.EGO_RULES[int(row["ego_rule"])])
        assert rules[-1] == window.metadata["ego_rule"]
        episode = int(row["ego_episode"])
        assert (None if episode == -1 else sumo.EPISODE_KINDS[episode]) == window.metadata["ego_episode"]
    assert set(rules) <= set(sumo.EGO_RULES) and set(rules) & {"leader", "crossing"}
    # the manifest checks that ego_rule and ego_episode come together
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["arrays"].remove("ego_rule")
    with pytest.raises(CacheError, match="without both of ego_rule, ego_episode"):
        validate_manifest(manifest, folder / "manifest.json")


def test_batches_carry_follows_ego_and_ego_rule(interacting):
    folder, _ = interacting
    cache = ScenarioCache(folder)
    stored = np.stack([cache[i]["follows_ego"] for i in range(len(cache))])
    rules = np.array([cache[i]["ego_rule"] for i in range(len(cache))])
    wide = ScenarioDataset(cache, max_agents=cache.config.max_agents + 3, max_polylines=8)
    batch = wide.__getitems__([3, 0, 2])
    assert batch["follows_ego"].shape == (3, cache.config.max_agents + 3)
    assert str(batch["follows_ego"].dtype) == "torch.bool" and str(batch["ego_rule"].dtype) == "torch.int64"
    np.testing.assert_array_equal(batch["follows_ego"][:, : cache.config.max_agents].numpy(), stored[[3, 0, 2]])
    assert not batch["follows_ego"][:, cache.config.max_agents :].any()  # padding rows: False
    assert not (batch["follows_ego"] & ~batch["agent_mask"]).any()
    np.testing.assert_array_equal(batch["ego_rule"].numpy(), rules[[3, 0, 2]])
    narrow = ScenarioDataset(cache, max_agents=2, max_polylines=8)[1]
    np.testing.assert_array_equal(narrow["follows_ego"].numpy(), stored[1, :2])


def test_random_cache_has_none_of_them(tmp_path: Path):
    folder = _convert(tmp_path / "sumo", "random", windows=2)
    cache = ScenarioCache(folder)
    assert not set(EGO_ARRAYS) & set(cache.arrays)
    assert not [path for path in folder.glob("shard_*/*.npy") if path.stem in EGO_ARRAYS]
    assert not {"follows_ego", "ego_rule"} & set(ScenarioDataset(cache, max_agents=4, max_polylines=4)[0])


def test_label_occlusion_keeps_them(interacting, tmp_path: Path, capsys):
    from rmp.cli import main

    source, _ = interacting
    folder = Path(shutil.copytree(source, tmp_path / "cache"))
    before = _ego_files(folder)
    for observers in ("2", "1"):  # with views, then back to one observer (which removes the views)
        assert main(["label-occlusion", str(folder), "--seed", "5", "--observers", observers]) == 0
        capsys.readouterr()
        cache = ScenarioCache(folder)
        assert set(EGO_ARRAYS) | {"visibility", "occlusion_ego"} <= set(cache.arrays)
        assert _ego_files(folder) == before and verify_cache(folder) == []
        assert {"follows_ego", "ego_rule", "visibility"} <= set(ScenarioDataset(cache, max_agents=4, max_polylines=4)[0])
    # a re-labelling can neither remove nor rewrite them
    with pytest.raises(ValueError, match="only the occlusion label arrays .* can be removed, not \\['follows_ego'\\]"):
        replace_shard_arrays(ScenarioCache(folder), lambda arrays: {}, {"method": "test"}, remove=("follows_ego",))
    with pytest.raises(ValueError, match="a re-labelling writes only the occlusion label arrays"):
        replace_shard_arrays(ScenarioCache(folder), lambda arrays: {"ego_rule": np.asarray(arrays["ego_rule"])},
                             {"method": "test"})
    assert _ego_files(folder) == before and verify_cache(folder) == []


def test_verify_names_an_ego_rule_that_indexes_nothing(interacting, tmp_path: Path):
    source, _ = interacting
    folder = Path(shutil.copytree(source, tmp_path / "cache"))
    path = folder / "shard_00000" / "ego_rule.npy"
    rules = np.load(path)
    rules[1] = len(sumo.EGO_RULES)
    path.unlink()  # a new file of the same size: only the values differ
    np.save(path, rules)
    assert any("ego_rule.npy: 1 rows (first: row 1, value 3) index nothing" in problem
               for problem in verify_cache(folder, checksums=False))  # fmt: skip
