"""Several observers per window (``label_cache(observers=V)``, ``rmp label-occlusion --observers V``):
distinct observers, view 0 as the single-observer labelling, workers, missing views, the loader's
``observer=``, and a single-observer re-labelling removing the views."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rmp.data.cache import CacheConfig, CacheError, ScenarioCache, label_digest, verify_cache, write_cache
from rmp.data.loader import ScenarioDataset
from rmp.masking import occlusion_mask
from rmp.occlusion import UNKNOWN, OcclusionConfig, label_cache, label_command, label_visibility
from rmp.scenario import AgentType, Scenario
from tests.test_occlusion import convert_seed, make_scenario

CONFIG = OcclusionConfig()
VEHICLE, PEDESTRIAN = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN)


def two_vehicles(seed: int) -> list[Scenario]:
    """A scene whose only vehicles valid over the whole window are its first two agents."""
    scenario = make_scenario(seed)
    scenario.agent_type[:] = PEDESTRIAN
    scenario.agent_type[:2] = VEHICLE  # make_scenario's first three agents are valid throughout
    return [scenario]


def make_cache(folder: Path, convert=convert_seed, count: int = 5) -> Path:
    write_cache(
        folder, list(range(count)), convert, source="synthetic", split="train", time_step=0.1, history_steps=3,
        future_steps=2, config=CacheConfig(max_agents=16, max_polylines=4), items_per_shard=2, progress=False,
    )
    return folder


@pytest.fixture(scope="module")
def unlabelled(tmp_path_factory) -> Path:
    return make_cache(tmp_path_factory.mktemp("views") / "cache")


def labelled_copy(unlabelled: Path, tmp_path: Path, **options) -> Path:
    folder = Path(shutil.copytree(unlabelled, tmp_path / "cache"))
    label_cache(folder, seed=5, **options)
    return folder


def whole(folder: Path, name: str) -> np.ndarray:
    """One array of every shard, concatenated."""
    return np.concatenate([np.asarray(arrays[name]) for arrays in ScenarioCache(folder).shard_arrays()])


def test_views_have_distinct_observers_and_their_own_labels(unlabelled: Path, tmp_path: Path) -> None:
    folder = labelled_copy(unlabelled, tmp_path, observers=3)
    cache = ScenarioCache(folder)
    assert cache.observers == 3
    differing = 0
    for index in range(len(cache)):
        row = cache[index]
        views, egos = np.asarray(row["visibility_views"]), np.asarray(row["occlusion_egos"])
        valid, types, states = np.asarray(row["valid"]), np.asarray(row["agent_type"]), np.asarray(row["states"])
        assert views.shape == (3, 16, 5) and views.dtype == np.int8 and egos.dtype == np.int16
        observed = egos[egos >= 0]
        assert len(set(observed.tolist())) == len(observed) and egos[0] >= 0
        full_vehicles = set(np.flatnonzero(valid.all(1) & (types == VEHICLE)).tolist())
        # a view is missing only when every other vehicle valid throughout already has one
        assert set(egos[1:][egos[1:] >= 0].tolist()) <= full_vehicles - {int(egos[0])}
        assert (egos[1:] >= 0).sum() == min(2, len(full_vehicles - {int(egos[0])}))
        keep = valid.any(1)
        for view, observer in enumerate(egos):
            if observer < 0:
                assert (views[view] == UNKNOWN).all()
                continue
            expected = label_visibility(states[keep], valid[keep], types[keep], int(np.flatnonzero(keep).tolist().index(observer)),
                                        CONFIG)
            np.testing.assert_array_equal(views[view][keep], expected)
            assert (views[view][~keep] == UNKNOWN).all()
        differing += int(any(egos[v] >= 0 and not np.array_equal(views[v], views[0]) for v in (1, 2)))
    assert differing >= 2  # the views are other points of view, not copies of view 0
    record = json.loads((folder / "manifest.json").read_text())["labels"]
    assert record["observers"] == 3 and "--observers 3" in label_command(folder, record)
    assert verify_cache(folder) == []


@pytest.mark.parametrize("observer", ["random", "recording"])
def test_view_zero_is_the_single_observer_labelling(unlabelled: Path, tmp_path: Path, observer: str) -> None:
    folder = labelled_copy(unlabelled, tmp_path, observer=observer)
    single_record = json.loads((folder / "manifest.json").read_text())["labels"]
    visibility, ego = whole(folder, "visibility"), whole(folder, "occlusion_ego")
    summary = label_cache(folder, seed=5, observer=observer, observers=4)
    assert summary.views == 4 and summary.occluded_all_views >= summary.occluded
    np.testing.assert_array_equal(whole(folder, "visibility"), visibility)
    np.testing.assert_array_equal(whole(folder, "occlusion_ego"), ego)
    np.testing.assert_array_equal(whole(folder, "visibility_views")[:, 0], visibility)
    np.testing.assert_array_equal(whole(folder, "occlusion_egos")[:, 0], ego)
    record = json.loads((folder / "manifest.json").read_text())["labels"]
    assert record == {**single_record, "observers": 4} and label_digest(record) != label_digest(single_record)


def test_views_do_not_depend_on_workers(unlabelled: Path, tmp_path: Path) -> None:
    one = labelled_copy(unlabelled, tmp_path / "one", observers=3, workers=1)
    two = labelled_copy(unlabelled, tmp_path / "two", observers=3, workers=2)
    for name in ("visibility", "occlusion_ego", "visibility_views", "occlusion_egos"):
        np.testing.assert_array_equal(whole(one, name), whole(two, name))


def test_too_few_vehicles_give_views_without_observer(tmp_path: Path) -> None:
    folder = make_cache(tmp_path / "cache", convert=two_vehicles, count=3)
    summary = label_cache(folder, seed=1, observers=4)
    assert summary.views == 4 and summary.missing_views == 3 * 2
    assert "6 of 9 extra views had no such vehicle" in summary.explain()
    cache = ScenarioCache(folder)
    for index in range(len(cache)):
        row = cache[index]
        egos, views = np.asarray(row["occlusion_egos"]), np.asarray(row["visibility_views"])
        full_vehicles = np.flatnonzero(np.asarray(row["valid"]).all(1) & (np.asarray(row["agent_type"]) == VEHICLE))
        assert sorted(egos[:2].tolist()) == sorted(full_vehicles.tolist()) and egos[2:].tolist() == [-1, -1]
        assert (views[2:] == UNKNOWN).all() and (views[1] != UNKNOWN).any()
    batch = ScenarioDataset(cache, observer=3).__getitems__([0, 1, 2])
    assert batch["occlusion_ego"].tolist() == [-1, -1, -1]
    # the occlusion mask shows what is UNKNOWN: a view without observer hides nothing
    history = batch["history_steps"]
    shown = occlusion_mask(history, batch["visibility"])
    np.testing.assert_array_equal(shown.numpy(), occlusion_mask(history, torch.full_like(batch["visibility"], UNKNOWN)).numpy())


def test_dataset_observer_reads_one_view(unlabelled: Path, tmp_path: Path) -> None:
    assert ScenarioCache(unlabelled).observers == 0
    with pytest.raises(ValueError, match="no occlusion labels"):
        ScenarioDataset(unlabelled, observer=0)
    folder = labelled_copy(unlabelled, tmp_path, observers=3)
    views, egos = whole(folder, "visibility_views"), whole(folder, "occlusion_egos")
    indices = [4, 0, 3, 1]  # across shards, out of order
    for observer in range(3):
        batch = ScenarioDataset(folder, max_agents=8, observer=observer).__getitems__(indices)
        np.testing.assert_array_equal(batch["visibility"].numpy(), views[indices, observer, :8])
        np.testing.assert_array_equal(batch["occlusion_ego"].numpy(), egos[indices, observer])
    plain = ScenarioDataset(folder, max_agents=8).__getitems__(indices)
    np.testing.assert_array_equal(plain["visibility"].numpy(), views[indices, 0, :8])
    assert ScenarioDataset(folder, max_agents=8, observer=2)[3]["visibility"].shape == (8, 5)
    for bad in (3, -1):
        with pytest.raises(ValueError, match=rf"{folder}.*3 views"):
            ScenarioDataset(folder, observer=bad)
    label_cache(folder, seed=5)  # one observer: view 0 is the plain visibility
    assert ScenarioCache(folder).observers == 1
    np.testing.assert_array_equal(ScenarioDataset(folder, observer=0).__getitems__(indices)["visibility"].numpy(),
                                  views[indices, 0, :16])
    with pytest.raises(ValueError, match="1 views"):
        ScenarioDataset(folder, observer=1)


def test_single_observer_relabelling_removes_the_views(unlabelled: Path, tmp_path: Path) -> None:
    folder = labelled_copy(unlabelled, tmp_path)
    single_record = json.loads((folder / "manifest.json").read_text())["labels"]
    label_cache(folder, seed=5, observers=3)
    summary = label_cache(folder, seed=5)
    assert summary.views == 1 and summary.missing_views == 0
    cache = ScenarioCache(folder)
    assert cache.observers == 1 and not cache.has("visibility_views") and not cache.has("occlusion_egos")
    for shard in cache.shard_folders():
        meta = json.loads((shard / "meta.json").read_text())
        assert not {"visibility_views", "occlusion_egos"} & (set(meta["arrays"]) | set(meta["files"]))
        assert not (shard / "visibility_views.npy").exists() and not (shard / "occlusion_egos.npy").exists()
        assert meta["labels"] == single_record  # the record (and digest) of a single-observer labelling is unchanged
    assert verify_cache(folder) == []


class Killed(BaseException):
    pass


def test_mixed_or_damaged_views_are_refused(unlabelled: Path, tmp_path: Path, monkeypatch) -> None:
    folder = labelled_copy(unlabelled, tmp_path, observers=3)
    real_rename, calls = os.rename, []

    def kill_on_second_shard(source, target):
        calls.append(source)
        if len(calls) == 3:  # shard 0 swapped (2 renames); killed as shard 1 is swapped
            raise Killed
        return real_rename(source, target)

    monkeypatch.setattr(os, "rename", kill_on_second_shard)
    with pytest.raises(Killed):
        label_cache(folder, seed=5)  # one observer over three: killed part-way
    monkeypatch.undo()
    with pytest.raises(CacheError, match="an interrupted re-labelling"):
        ScenarioCache(folder)
    assert not ScenarioCache(folder, check_labels=False).has("visibility_views")  # never listed beside a shard without them
    label_cache(folder, seed=5, observers=3)  # finishing either way makes it whole
    assert verify_cache(folder) == [] and ScenarioCache(folder).observers == 3
    # a shard whose views are of another count than its labels record
    shard = folder / "shard_00001"
    views = np.load(shard / "visibility_views.npy")
    (shard / "visibility_views.npy").unlink()  # a new file, not the hard link other copies share
    np.save(shard / "visibility_views.npy", views[:, :2])
    assert any("visibility_views.npy" in problem for problem in verify_cache(folder, checksums=False))
    with pytest.raises(CacheError, match=r"visibility_views.npy: shape \(2, 2, 16, 5\), the manifest implies \(2, 3, 16, 5\)"):
        ScenarioCache(folder)[2]


def test_views_beside_labels_of_one_observer_are_refused(unlabelled: Path, tmp_path: Path) -> None:
    from rmp.data.cache import replace_shard_arrays

    folder = labelled_copy(unlabelled, tmp_path, observers=3)
    record = json.loads((folder / "manifest.json").read_text())["labels"]
    single = {key: value for key, value in record.items() if key != "observers"}
    # a re-labelling that replaced visibility but kept the views (what an rmp without views did)
    replace_shard_arrays(ScenarioCache(folder), lambda arrays: {"visibility": np.asarray(arrays["visibility"]),
                                                                "occlusion_ego": np.asarray(arrays["occlusion_ego"])}, single)
    with pytest.raises(CacheError, match="views left from an earlier labelling.*rmp label-occlusion"):
        ScenarioCache(folder)
    assert any("views left from an earlier labelling" in problem for problem in verify_cache(folder, checksums=False))
    label_cache(folder, seed=5)
    assert ScenarioCache(folder).observers == 1 and verify_cache(folder) == []


def test_command_line_observers(unlabelled: Path, tmp_path: Path, capsys) -> None:
    from rmp.cli import main

    folder = Path(shutil.copytree(unlabelled, tmp_path / "cache"))
    assert main(["label-occlusion", str(folder), "--observers", "3", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[: out.rindex("}") + 1])
    assert summary["views"] == 3 and summary["missing_views"] == int((whole(folder, "occlusion_egos") < 0).sum())
    assert "3 views per window" in out and ScenarioCache(folder).observers == 3
    np.testing.assert_array_equal(whole(folder, "visibility_views"), whole(labelled_copy(unlabelled, tmp_path / "api", observers=3),
                                                                            "visibility_views"))
    with pytest.raises(SystemExit) as error:
        main(["label-occlusion", str(folder), "--observers", "0"])
    assert error.value.code == 2 and "--observers: must be >= 1, got 0" in capsys.readouterr().err
