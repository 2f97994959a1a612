"""Fault 5 of issue 13: an interrupted re-labelling left new visibility beside old egos."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from rmp.data.cache import ScenarioCache, verify_cache
from rmp.occlusion import label_cache
from tests.faults.test_cache_faults import convert


class Killed(BaseException):
    pass


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """The cache labelled with ego 0, and a copy labelled with ego 1 (the reference)."""
    base = tmp_path_factory.mktemp("label")
    convert(base / "old")
    label_cache(base / "old", ego=0)
    shutil.copytree(base / "old", base / "new")
    label_cache(base / "new", ego=1)
    return base


def shard_labels(folder, index):
    shard = folder / f"shard_{index:05d}"
    meta = json.loads((shard / "meta.json").read_text())
    return np.load(shard / "visibility.npy"), np.load(shard / "occlusion_ego.npy"), meta["labels"]["ego"]


def test_5_killed_relabelling_leaves_every_shard_whole_and_says_so(labelled, tmp_path, monkeypatch):
    folder = shutil.copytree(labelled / "old", tmp_path / "c")
    real_rename, calls = os.rename, []

    def kill_on_second_shard(src, dst):
        calls.append(src)
        if len(calls) == 3:  # shard 0 swapped (2 renames); killed as shard 1 is swapped
            raise Killed
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", kill_on_second_shard)
    with pytest.raises(Killed):
        label_cache(folder, ego=1)
    monkeypatch.undo()
    cache = ScenarioCache(folder)
    assert len(cache) == 12
    for index, source in ((0, "new"), (1, "old"), (2, "old")):
        visibility, egos, ego = shard_labels(folder, index)
        expected_visibility, expected_egos, expected_ego = shard_labels(labelled / source, index)
        assert ego == expected_ego and np.array_equal(egos, expected_egos) and np.array_equal(visibility, expected_visibility)
    problems = verify_cache(folder)
    assert len(problems) == 1 and "shard_00000" in problems[0] and "interrupted re-labelling" in problems[0]
    label_cache(folder, ego=1)
    assert verify_cache(folder) == []


def test_5_kill_between_the_two_renames_of_a_swap_is_undone_on_open(labelled, tmp_path, monkeypatch):
    folder = shutil.copytree(labelled / "old", tmp_path / "c")
    real_rename, calls = os.rename, []

    def kill_mid_swap(src, dst):
        calls.append(src)
        if len(calls) == 2:  # shard 0 renamed aside, the new one not yet in place
            raise Killed
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", kill_mid_swap)
    with pytest.raises(Killed):
        label_cache(folder, ego=1)
    monkeypatch.undo()
    assert not (folder / "shard_00000").exists()
    ScenarioCache(folder)  # puts the old shard back
    assert verify_cache(folder) == [] and shard_labels(folder, 0)[2] == 0
