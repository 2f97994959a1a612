import pytest
import numpy as np
import torch

from rmp.data.loader import ScenarioDataModule, ScenarioDataset, make_loader


def test_batch_shapes_and_padding(synthetic_root):
    dataset = ScenarioDataset(synthetic_root / "train", max_agents=80, max_polylines=20)
    batch = dataset.__getitems__([0, 50, 95])
    assert batch["agent_states"].shape == (3, 80, 50, 7)
    assert batch["map_points"].shape == (3, 20, 10, 2)
    # synthetic scenarios have 12 agents: rows 12.. are padding
    assert not batch["agent_mask"][:, 12:].any() and batch["agent_mask"][:, :12].any(dim=1).all()
    assert (batch["agent_type"][:, 12:] == -1).all()
    assert (batch["agent_states"][~batch["agent_valid"]] == 0).all()
    assert (batch["focal_index"] == 0).all()


def test_nearest_first_cut(synthetic_root):
    full = ScenarioDataset(synthetic_root / "train", max_agents=12, max_polylines=50)
    cut = ScenarioDataset(synthetic_root / "train", max_agents=4, max_polylines=5)
    a, b = full[7], cut[7]
    torch.testing.assert_close(b["agent_states"], a["agent_states"][:4])
    last = 19
    valid = a["agent_valid"][2:, last]
    dist = a["agent_states"][2:, last, :2].norm(dim=-1)[valid]
    assert torch.all(dist[1:] >= dist[:-1] - 1e-4)
    # the kept polylines are the cache's first ones, which come nearest to the agents first
    torch.testing.assert_close(b["map_points"], a["map_points"][:5])


def test_batched_read_matches_single_reads(synthetic_root):
    dataset = ScenarioDataset(synthetic_root / "train", max_agents=8, max_polylines=16)
    batch = dataset.__getitems__([90, 3, 41])  # three different shards, out of order
    for row, index in enumerate([90, 3, 41]):
        single = dataset[index]
        for key, value in single.items():
            assert torch.equal(batch[key][row], value), key


def test_loader_deterministic_for_seed_with_workers(synthetic_root):
    dataset = ScenarioDataset(synthetic_root / "train", max_agents=8, max_polylines=16)
    runs = []
    for _ in range(2):
        loader = make_loader(dataset, batch_size=16, shuffle=True, seed=3, workers=2)
        runs.append(torch.cat([b["index"] for b in loader]))
    assert torch.equal(runs[0], runs[1])
    assert sorted(runs[0].tolist()) == list(range(96))


def test_datamodule_splits(synthetic_root):
    module = ScenarioDataModule(synthetic_root, batch_size=8, max_agents=6, max_polylines=10, workers=0)
    batch = next(iter(module.train_dataloader()))
    assert batch["agent_states"].shape[:3] == (8, 6, 50)
    assert len(module.val_dataloader().dataset) == 32


def test_epoch_shuffle_depends_only_on_seed_and_epoch():
    from rmp.data.loader import EpochShuffle

    a, b = EpochShuffle(50, seed=1), EpochShuffle(50, seed=1)
    first = list(a)
    a.set_epoch(1)
    b.set_epoch(1)
    assert list(a) == list(b) != first
    assert sorted(first) == list(range(50))


def test_spread_limits_are_nested_spread_over_the_split_and_the_same_for_every_seed(synthetic_root):
    from rmp.data.loader import ScenarioDataModule, limited_indices

    small, large = limited_indices(96, 20, "spread"), limited_indices(96, 50, "spread")
    assert set(small) <= set(large) and len(set(large)) == 50 and list(large) == sorted(large)
    assert small.max() > 40  # not the first windows: spread over the split
    assert list(limited_indices(96, 20, "first")) == list(range(20))
    # what a training run reads: the same windows whatever its seed, and only those
    seen = []
    for seed in (0, 1):
        module = ScenarioDataModule(synthetic_root, batch_size=4, workers=0, seed=seed, limit_train=20, limit_order="spread")
        indices = sorted(int(i) for batch in module.train_dataloader() for i in batch["index"])
        seen.append(indices)
    assert seen[0] == seen[1] == [int(i) for i in small]
    with pytest.raises(ValueError, match="limit_order"):
        ScenarioDataModule(synthetic_root, limit_order="random")
