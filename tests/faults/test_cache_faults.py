"""Faults 8, 10 of issue 13: a conversion resume that trusted meta.json, damaged caches read without
a file name."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rmp.cli import main
from rmp.data.cache import CacheError, ScenarioCache, verify_cache, write_cache
from rmp.data.loader import ScenarioDataset
from rmp.data.synthetic import convert_synthetic


def convert(folder, count=12, **kwargs):
    return write_cache(folder, list(range(count)), convert_synthetic, source="synthetic", split="train", time_step=0.1,
                       history_steps=20, future_steps=30, items_per_shard=4, progress=False, **kwargs)


@pytest.fixture(scope="module")
def cache_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cache") / "train"
    convert(folder)
    return folder


def fresh(cache_folder, tmp_path):
    return shutil.copytree(cache_folder, tmp_path / "train")


# ----------------------------------------------------------------------------- 8: resume verifies shards


def test_8_truncated_shard_is_rebuilt_on_resume(cache_folder, tmp_path, capsys):
    folder = fresh(cache_folder, tmp_path)
    good = (folder / "shard_00001" / "states.npy").read_bytes()
    (folder / "shard_00001" / "states.npy").write_bytes(good[: len(good) // 2])
    assert main(["data", "verify", str(folder)]) == 1
    assert "shard_00001/states.npy" in capsys.readouterr().out
    summary = convert(folder)
    assert summary.repaired_shards == 1 and summary.resumed_shards == 2
    assert (folder / "shard_00001" / "states.npy").read_bytes() == good
    assert verify_cache(folder) == [] and main(["data", "verify", str(folder)]) == 0


def test_8_flipped_byte_and_folder_without_meta_are_rebuilt(cache_folder, tmp_path):
    folder = fresh(cache_folder, tmp_path)
    path = folder / "shard_00000" / "map_points.npy"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # same size, other content
    path.write_bytes(bytes(data))
    assert any("checksum" in p for p in verify_cache(folder))
    (folder / "shard_00002" / "meta.json").unlink()  # used to fail every rerun with "Directory not empty"
    summary = convert(folder)
    assert summary.repaired_shards == 2 and verify_cache(folder) == []


# ----------------------------------------------------------------------------- 10: damaged caches name the file


def edit_manifest(folder, change):
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps(change(manifest)))


@pytest.mark.parametrize("change, message", [
    (lambda m: [], "holds a list, not an object"),
    (lambda m: {k: v for k, v in m.items() if k != "shards"}, r"missing keys \['shards'\]"),
    (lambda m: {**m, "colour": 1}, r"unknown keys \['colour'\]"),
    (lambda m: {**m, "cache_config": {**m["cache_config"], "extra": 1}}, "'cache_config' has keys"),
    (lambda m: {**m, "shards": [{"name": "../../etc", "count": m["count"]}]}, "name '../../etc'"),
    (lambda m: {**m, "count": m["count"] + 1}, "the shards hold"),
])
def test_10_manifest_is_checked_against_a_schema(cache_folder, tmp_path, change, message):
    folder = fresh(cache_folder, tmp_path)
    edit_manifest(folder, change)
    with pytest.raises(CacheError, match=message) as error:
        ScenarioCache(folder)
    assert "manifest.json" in str(error.value)


def test_10_empty_npy_and_short_shard_name_the_file(cache_folder, tmp_path, capsys):
    folder = fresh(cache_folder, tmp_path)
    (folder / "shard_00000" / "valid.npy").write_bytes(b"")
    with pytest.raises(CacheError, match=r"shard_00000/valid.npy: cannot be read"):
        ScenarioDataset(folder, 4, 8)[0]
    states = np.load(folder / "shard_00001" / "states.npy")
    np.save(folder / "shard_00001" / "states.npy", states[:2])  # fewer rows than the manifest says
    with pytest.raises(CacheError, match=r"shard_00001/states.npy: shape \(2,"):
        ScenarioDataset(folder, 4, 8)[5]
    assert main(["data", "info", str(folder)]) == 1
    assert main(["data", "verify", str(folder), "--quick"]) == 1
    out = capsys.readouterr().out
    assert "valid.npy" in out and "shard_00001/states.npy" in out


def test_10_corrupt_plan_json_names_the_file(cache_folder, tmp_path):
    folder = fresh(cache_folder, tmp_path)
    (folder / "plan.json").write_text("{not json")
    with pytest.raises(CacheError, match=r"plan.json: damaged JSON"):
        convert(folder)
