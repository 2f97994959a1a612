import json

import numpy as np
import pytest

from rmp.cli import main
from rmp.data.cache import ScenarioCache, write_cache
from rmp.data.split import log_groups, plan_split, split_cache
from rmp.data.synthetic import random_scenario

KW = dict(split="all", time_step=0.1, history_steps=20, future_steps=30, progress=False)


def windows(item):
    """Overlapping windows of 6 'recordings': scenario ids as the SUMO benchmark writes them."""
    scenario = random_scenario(item)
    scenario.scenario_id = f"grid-run{item % 6}-{100 * item:05d}-veh{item}"
    return [scenario]


@pytest.fixture()
def cache(tmp_path):
    write_cache(tmp_path / "all", list(range(40)), windows, source="sumo", items_per_shard=16, **KW)
    return tmp_path / "all"


def test_groups_per_source():
    assert log_groups(["grid-run1-00100-veh1", "grid-run1-00200-veh7"], "sumo") == ["grid-run1", "grid-run1"]
    ids = ["scene-0103_" + "a" * 32, "scene-0103_" + "b" * 32, "scene-0916_" + "c" * 32, "waymo123"]
    assert log_groups(ids, "scenarionet") == ["scene-0103", "scene-0103", "scene-0916", "waymo123"]
    assert log_groups(["x1", "x2"], "argoverse2") == ["x1", "x2"]
    assert log_groups(["a-1", "a-2"], "sumo", by="scenario") == ["a-1", "a-2"]
    assert log_groups(["log7/frame3"], "argoverse2", pattern=r"^(log\d+)/") == ["log7"]
    with pytest.raises(ValueError, match="group"):
        log_groups(["x"], "sumo", pattern="no-group")


def test_plan_is_seeded_and_keeps_groups_whole():
    groups = [f"log{k % 7}" for k in range(70)]
    a = plan_split(groups, (0.7, 0.15, 0.15), ("train", "val", "test"), seed=3)
    assert a == plan_split(groups, (0.7, 0.15, 0.15), ("train", "val", "test"), seed=3)
    assert sorted(sum(a.values(), [])) == list(range(70))
    for name, rows in a.items():
        assert rows, name
        for other, other_rows in a.items():
            if other != name:
                assert not {groups[r] for r in rows} & {groups[r] for r in other_rows}
    many = [f"log{k % 40}" for k in range(120)]
    assert plan_split(many, (0.7, 0.15, 0.15), ("train", "val", "test"), seed=4) != plan_split(
        many, (0.7, 0.15, 0.15), ("train", "val", "test"), seed=3)


def test_split_cache_writes_caches_that_load(cache, tmp_path):
    result = split_cache(cache, tmp_path / "out", (0.5, 0.25, 0.25), seed=1)
    source = ScenarioCache(cache)
    total = 0
    for name in ("train", "val", "test"):
        part = ScenarioCache(tmp_path / "out" / name)
        assert part.manifest["split"] == name and part.history_steps == 20
        total += len(part)
        for k, row in enumerate(result.rows[name][:3]):  # rows copied exactly
            np.testing.assert_array_equal(part[k]["states"], source[row]["states"])
            assert str(part[k]["scenario_id"]) == str(source[row]["scenario_id"])
    assert total == 40
    listing = json.loads((tmp_path / "out" / "splits.json").read_text())
    runs = [set(listing["splits"][n]["groups"]) for n in ("train", "val", "test")]
    assert not (runs[0] & runs[1]) and not (runs[0] & runs[2]) and not (runs[1] & runs[2])


def test_cli(cache, tmp_path, capsys):
    assert main(["data", "split", str(cache), str(tmp_path / "o"), "--fractions", "0.8", "0.2", "--names", "train", "val"]) == 0
    out = capsys.readouterr().out
    assert "train:" in out and "val:" in out and "logs" in out
    assert main(["data", "split", str(cache), str(tmp_path / "o"), "--fractions", "0.8", "0.2", "--names", "train", "val"]) == 2
    assert "already holds a cache" in capsys.readouterr().err
