import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from rmp.data.cache import FORMAT_VERSION, CacheConfig, CacheError, ScenarioCache, Skip, write_cache
from rmp.data.synthetic import convert_synthetic, random_scenario
from rmp.scenario import denormalize

KW = dict(source="synthetic", split="train", time_step=0.1, history_steps=20, future_steps=30, progress=False)


def convert_with_failures(item):
    if item % 7 == 3:
        raise ValueError(f"broken item {item}")
    if item % 7 == 5:
        return [Skip(str(item), "nothing to keep")]
    return convert_synthetic(item)


def test_round_trip_values_and_frame(tmp_path):
    summary = write_cache(tmp_path / "c", list(range(10)), convert_synthetic, items_per_shard=4, **KW)
    assert summary.count == 10 and summary.shards == 3
    cache = ScenarioCache(tmp_path / "c")
    assert len(cache) == 10 and cache.manifest["format_version"] == FORMAT_VERSION
    for index in (0, 5, 9):
        original = random_scenario(index)
        back = denormalize(cache.scenario(index))
        # rows are reordered nearest first: match by track id
        for row, track in enumerate(back.track_ids):
            source = list(original.track_ids).index(track)
            ok = original.valid[source]
            np.testing.assert_array_equal(back.valid[row], ok)
            np.testing.assert_allclose(back.states[row][ok], original.states[source][ok], atol=5e-3)


def test_agents_and_polylines_nearest_first(tmp_path):
    config = CacheConfig(max_agents=5, max_polylines=12)
    write_cache(tmp_path / "c", [4], convert_synthetic, config=config, **KW)
    row = ScenarioCache(tmp_path / "c")[0]
    original = random_scenario(4)
    assert row["track_ids"][0] == original.track_ids[original.focal_index]
    assert row["track_ids"][1] == original.track_ids[original.ego_index]
    last = 19
    dist = np.linalg.norm(row["states"][2:, last, :2], axis=-1)
    has = row["valid"][2:, last]
    assert np.all(np.diff(dist[has]) >= -1e-4)
    # polylines come nearest first to the predicted agents: the anchor (origin), the scored ones, the ego
    chosen = row["valid"][:, last] & (row["scored"] | (np.arange(len(row["scored"])) == row["ego_index"]))
    agents = np.concatenate([np.zeros((1, 2)), row["states"][:, last, :2][chosen]])
    d = np.linalg.norm(row["map_points"][:, :, None] - agents[None, None], axis=-1).min(axis=2)
    gap = np.where(row["map_valid"], d, np.inf).min(axis=1)
    assert np.all(np.diff(gap[row["map_type"] >= 0]) >= -1e-4)


def test_skips_are_counted_and_listed(tmp_path):
    summary = write_cache(tmp_path / "c", list(range(14)), convert_with_failures, items_per_shard=5, **KW)
    assert summary.count == 10
    reasons = sorted(s["reason"] for s in summary.skipped)
    assert len(reasons) == 4 and any("broken item 3" in r for r in reasons)
    assert ScenarioCache(tmp_path / "c").manifest["num_skipped"] == 4
    with pytest.raises(CacheError, match="strict"):
        write_cache(tmp_path / "d", list(range(14)), convert_with_failures, items_per_shard=5, strict=True, **KW)


def test_killed_writer_leaves_no_readable_shard_and_rerun_finishes(tmp_path):
    folder = tmp_path / "c"
    script = textwrap.dedent(
        f"""
        import os, signal
        import numpy as np
        import rmp.data.cache as cache
        from rmp.data.synthetic import convert_synthetic
        real_save = np.save
        calls = []
        def dying_save(handle, array, allow_pickle=False):
            calls.append(1)
            if len(calls) == 20:  # in the middle of the second shard's arrays
                os.kill(os.getpid(), signal.SIGKILL)
            real_save(handle, array, allow_pickle=allow_pickle)
        cache.np.save = dying_save
        cache.write_cache({str(folder)!r}, list(range(12)), convert_synthetic, items_per_shard=4,
                          source="synthetic", split="train", time_step=0.1, history_steps=20, future_steps=30,
                          progress=False)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert result.returncode != 0
    assert (folder / "shard_00000" / "meta.json").exists()
    assert not (folder / "shard_00001").exists()  # the half-written shard is not in place
    assert list(folder.glob(".shard_00001.tmp-*"))
    with pytest.raises(CacheError, match="not a finished"):
        ScenarioCache(folder)
    summary = write_cache(folder, list(range(12)), convert_synthetic, items_per_shard=4, **KW)
    assert summary.resumed_shards == 1 and summary.count == 12
    assert not list(folder.glob(".shard_*"))
    assert len(ScenarioCache(folder)) == 12


def test_other_plan_or_version_is_refused(tmp_path):
    write_cache(tmp_path / "c", list(range(4)), convert_synthetic, **KW)
    with pytest.raises(CacheError, match="different plan"):
        write_cache(tmp_path / "c", list(range(5)), convert_synthetic, **KW)
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    manifest["format_version"] = FORMAT_VERSION + 1
    (tmp_path / "c" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match="format version"):
        ScenarioCache(tmp_path / "c")


def test_parallel_conversion_equals_serial(tmp_path):
    write_cache(tmp_path / "a", list(range(9)), convert_synthetic, items_per_shard=3, workers=1, **KW)
    write_cache(tmp_path / "b", list(range(9)), convert_synthetic, items_per_shard=3, workers=2, **KW)
    a, b = ScenarioCache(tmp_path / "a"), ScenarioCache(tmp_path / "b")
    for i in range(9):
        np.testing.assert_array_equal(a[i]["states"], b[i]["states"])
