from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from rmp.data.loader import ScenarioDataset
from rmp.masking import (
    PROFILES,
    MaskConfig,
    Masker,
    apply_mask,
    conditional_mask,
    hash_keys,
    hidden_ratio,
    loss_target,
    motion_mask,
    occlusion_mask,
    patch_layout,
    patch_steps,
    patchwise_mask,
    pointwise_mask,
    time_mask,
)
from rmp.scenario import Visibility

RATIOS = (0.25, 0.5, 0.75)
OCC, VIS, OUT, UNK = (int(v) for v in (Visibility.OCCLUDED, Visibility.VISIBLE, Visibility.OUT_OF_VIEW, Visibility.UNKNOWN))


def make_batch(
    batch_size: int = 8, num_agents: int = 6, num_steps: int = 47, history_steps: int = 19, seed: int = 0, first_index: int = 0
) -> dict[str, torch.Tensor]:
    """A loader-like batch with partially valid tracks: late starts, early ends and holes."""
    rng = np.random.default_rng(seed)
    valid = np.ones((batch_size, num_agents, num_steps), bool)
    start = rng.integers(0, num_steps // 2, size=(batch_size, num_agents))
    end = rng.integers(num_steps // 2, num_steps + 1, size=(batch_size, num_agents))
    steps = np.arange(num_steps)
    valid &= (steps >= start[..., None]) & (steps < end[..., None])
    valid &= rng.random(valid.shape) > 0.1
    valid[:, 0, :] = True  # the focal row is complete
    valid[:, -1, :] = False  # a padding row
    states = rng.normal(size=(batch_size, num_agents, num_steps, 7)).astype(np.float32)
    states[~valid] = 0.0
    visibility = rng.choice([OCC, VIS, OUT], size=valid.shape).astype(np.int8)
    visibility[~valid] = UNK
    return {
        "agent_states": torch.from_numpy(states),
        "agent_valid": torch.from_numpy(valid),
        "agent_mask": torch.from_numpy(valid.any(-1)),
        "ego_index": torch.from_numpy(rng.integers(0, num_agents - 1, size=batch_size)),
        "focal_index": torch.zeros(batch_size, dtype=torch.int64),
        "history_steps": torch.full((batch_size,), history_steps, dtype=torch.int64),
        "index": torch.arange(first_index, first_index + batch_size, dtype=torch.int64),
        "visibility": torch.from_numpy(visibility),
    }


# the paper's three profiles, uniform over the grid (the forecast-like ones: tests/test_forecast_masks.py)
PAPER_PROFILES = ("pointwise", "patchwise", "time")


def profile_mask(profile: str, index: torch.Tensor, n: int, t: int, ratio: float, seed: int, epoch: int) -> torch.Tensor:
    if profile == "pointwise":
        return pointwise_mask(index, n, t, ratio, seed, epoch)
    if profile == "time":
        return time_mask(index, n, t, ratio, seed, epoch)
    if profile == "patchwise":
        return patchwise_mask(index, n, t, ratio, seed, epoch, min_steps=5, max_steps=10)
    raise ValueError(f"no uniform-profile helper for {profile!r}")


# ----------------------------------------------------------------------------- the hash


def test_hash_matches_python_splitmix_reference():
    mask64 = (1 << 64) - 1

    def mix(z: int) -> int:
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask64
        return z ^ (z >> 31)

    def reference(keys: list[int]) -> int:
        state = 0x9E3779B97F4A7C15
        for key in keys:
            state = mix(state ^ mix((key + 0x9E3779B97F4A7C15) & mask64))
        return state

    for keys in ([0], [1, 2, 3], [2**40 + 7, -3, 0, 123], [2**64 - 1, 5]):
        assert int(hash_keys(keys).item()) & mask64 == reference([k & mask64 for k in keys])
    # scalar keys folded in Python or as tensors give the same bits
    assert int(hash_keys([torch.tensor(5), 3, torch.tensor(-9)])) == int(hash_keys([5, 3, -9]))
    # vectorised over a tensor key: the same as one key at a time
    column = torch.arange(-5, 5)
    assert [int(v) for v in hash_keys([9, column])] == [int(hash_keys([9, k])) for k in range(-5, 5)]


# ----------------------------------------------------------------------------- realised ratios


@pytest.mark.parametrize("profile", PAPER_PROFILES)
@pytest.mark.parametrize("ratio", RATIOS)
def test_realised_ratio_matches_nominal(profile: str, ratio: float):
    # 47 steps is no multiple of any patch size in 5..10; the tracks are partially valid
    batch = make_batch(batch_size=64, num_agents=8, num_steps=47, seed=1)
    valid = batch["agent_valid"]
    n, t = valid.shape[1:]
    per_sample = torch.cat([
        hidden_ratio(profile_mask(profile, batch["index"], n, t, ratio, seed=3, epoch=epoch), valid)
        for epoch in range(40)
    ])  # 2560 independent draws
    mean = float(per_sample.mean())
    standard_error = float(per_sample.std()) / math.sqrt(len(per_sample))
    assert standard_error < 0.003
    assert abs(mean - ratio) < 4 * standard_error + 1e-4, (profile, ratio, mean, standard_error)


@pytest.mark.parametrize("profile", PAPER_PROFILES)
def test_every_step_is_hidden_with_probability_ratio(profile: str):
    # no position bias: the edges of the horizon (partial first / last patches) included
    ratio, draws = 0.5, 60
    index = torch.arange(400)
    hidden = torch.stack([~profile_mask(profile, index, 4, 23, ratio, seed=0, epoch=e) for e in range(draws)])
    if profile == "time":
        hidden = hidden[:, :, :1]  # agents share the draw
    per_step = hidden.to(torch.float64).mean(dim=(0, 1, 2))  # [T]
    # at one step, rows (draw, sample, agent) are independent Bernoulli(ratio) trials
    rows = hidden.shape[0] * hidden.shape[1] * hidden.shape[2]
    bound = 4.5 * math.sqrt(ratio * (1 - ratio) / rows)
    assert (per_step - ratio).abs().max() < bound, (per_step - ratio).abs().max()


def test_patchwise_does_not_always_hide_the_tail():
    # the authors' code hides the leftover tail every time; here the last step is hidden at the ratio
    index = torch.arange(2000)
    last_hidden = (~patchwise_mask(index, 2, 47, 0.25, seed=0)[..., -1]).to(torch.float64).mean()
    assert abs(float(last_hidden) - 0.25) < 0.03


# ----------------------------------------------------------------------------- patch structure


def test_patch_layout_is_contiguous_non_overlapping_with_sizes_in_range():
    index = torch.arange(200)
    patch_id, size = patch_layout(index, 5, 47, min_steps=5, max_steps=10, seed=2)
    assert patch_id.shape == (200, 5, 47) and size.shape == (200, 5)
    assert int(size.min()) == 5 and int(size.max()) == 10
    assert set(size.unique().tolist()) == set(range(5, 11))  # every size in range is drawn
    assert bool((patch_id[..., 0] == 0).all())
    steps = patch_id.diff(dim=-1)
    assert bool(((steps == 0) | (steps == 1)).all())  # each step is in exactly one patch, in order
    ids = patch_id.reshape(-1, 47).numpy()
    sizes = size.reshape(-1).numpy()
    for row, patch_size in zip(ids, sizes):
        lengths = np.bincount(row)
        assert (lengths[1:-1] == patch_size).all()  # interior patches have exactly the drawn size
        assert 1 <= lengths[0] <= patch_size and 1 <= lengths[-1] <= patch_size
    # the phase varies: patch boundaries do not all fall at the same steps
    assert len({int(row.tolist().index(1)) for row in ids}) > 5


def test_patchwise_mask_is_constant_within_each_patch():
    index = torch.arange(100)
    patch_id, _ = patch_layout(index, 6, 47, 5, 10, seed=4, epoch=1)
    shown = patchwise_mask(index, 6, 47, 0.5, seed=4, epoch=1, min_steps=5, max_steps=10)
    same_patch = patch_id[..., 1:] == patch_id[..., :-1]
    assert bool((shown[..., 1:] == shown[..., :-1])[same_patch].all())
    # and patches are decided separately: some neighbouring patches differ
    assert bool((shown[..., 1:] != shown[..., :-1])[~same_patch].any())


def test_patch_steps_scale_with_the_time_step():
    assert patch_steps((0.5, 1.0), 0.1) == (5, 10)
    assert patch_steps((0.5, 1.0), 0.2) == (3, 5)
    assert patch_steps((0.5, 1.0), 0.04) == (13, 25)
    assert patch_steps((0.5, 1.0), 1.0) == (1, 1)
    with pytest.raises(ValueError):
        patch_steps((1.0, 0.5), 0.1)
    masker = Masker(MaskConfig(profile="patchwise"), time_step=0.05)
    assert (masker.min_patch_steps, masker.max_patch_steps) == (10, 20)


def test_time_mask_hides_whole_steps_for_all_agents():
    shown = time_mask(torch.arange(30), 7, 50, 0.5, seed=1)
    assert bool((shown == shown[:, :1]).all())


# ----------------------------------------------------------------------------- task masks


def hand_batch() -> dict[str, torch.Tensor]:
    """2 samples x 3 agents x 5 steps; history 3 then 2 steps."""
    valid = torch.ones(2, 3, 5, dtype=torch.bool)
    valid[0, 2, 4] = False
    valid[1, 0, 0] = False
    visibility = torch.tensor([
        [[VIS, VIS, VIS, VIS, VIS], [OCC, VIS, OUT, VIS, OCC], [UNK, OUT, OCC, OCC, UNK]],
        [[UNK, VIS, VIS, VIS, VIS], [VIS, VIS, VIS, VIS, VIS], [OCC, OCC, VIS, OUT, VIS]],
    ], dtype=torch.int8)
    return {
        "agent_states": torch.arange(2 * 3 * 5 * 7, dtype=torch.float32).reshape(2, 3, 5, 7) + 1.0,
        "agent_valid": valid,
        "history_steps": torch.tensor([3, 2]),
        "ego_index": torch.tensor([1, 2]),
        "index": torch.tensor([10, 11]),
        "visibility": visibility,
    }


def grid(*rows: str) -> torch.Tensor:
    return torch.tensor([[c == "1" for c in row] for row in rows])


def test_motion_mask_hides_every_future_cell():
    batch = hand_batch()
    shown = motion_mask(batch["history_steps"], 3, 5)
    assert torch.equal(shown[0], grid("11100", "11100", "11100"))
    assert torch.equal(shown[1], grid("11000", "11000", "11000"))


def test_conditional_mask_shows_the_ego_future():
    batch = hand_batch()
    shown = conditional_mask(batch["history_steps"], batch["ego_index"], 3, 5)
    assert torch.equal(shown[0], grid("11100", "11111", "11100"))
    assert torch.equal(shown[1], grid("11000", "11000", "11111"))


def test_occlusion_mask_hides_future_and_unseen_history():
    batch = hand_batch()
    shown = occlusion_mask(batch["history_steps"], batch["visibility"])
    assert torch.equal(shown[0], grid("11100", "01000", "10000"))
    assert torch.equal(shown[1], grid("11000", "11000", "00000"))
    kept_out_of_view = occlusion_mask(batch["history_steps"], batch["visibility"], hide_out_of_view=False)
    assert torch.equal(kept_out_of_view[0], grid("11100", "01100", "11000"))
    assert torch.equal(kept_out_of_view[1], grid("11000", "11000", "00000"))


def test_masker_task_outputs_on_hand_grid():
    batch = hand_batch()
    out = Masker(MaskConfig(task="conditional"))(batch)
    expected = conditional_mask(batch["history_steps"], batch["ego_index"], 3, 5) & batch["agent_valid"]
    assert torch.equal(out["shown"], expected)
    assert torch.equal(out["target_mask"], batch["agent_valid"] & ~expected & out["agent_mask"][..., None])
    assert not bool(out["target_mask"][0, 1].any())  # the ego's future is given, not predicted
    everything = Masker(MaskConfig(task="motion", target_policy="all"))(batch)
    assert torch.equal(everything["target_mask"], batch["agent_valid"] & everything["agent_mask"][..., None])


def test_occlusion_task_without_labels_says_what_to_do():
    batch = hand_batch()
    del batch["visibility"]
    with pytest.raises(KeyError, match="label-occlusion"):
        Masker(MaskConfig(task="occlusion"))(batch)


# ----------------------------------------------------------------------------- validity, zeroing, targets


CONFIGS = [MaskConfig(task="pretrain", profile=p, ratio=r) for p in PROFILES for r in RATIOS] + [
    MaskConfig(task=task, target_policy=policy) for task in ("motion", "conditional", "occlusion") for policy in ("hidden", "all")
] + [
    MaskConfig(profile="patchwise", ratio=0.5, always_show_ego=True, target_policy="all"),
    MaskConfig(task="motion", profile="pointwise", ratio=0.3, profile_on_task=True),
    MaskConfig(task="occlusion", hide_out_of_view=False, always_show_ego=True),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.task}-{c.profile}-{c.ratio}-{c.target_policy}")
def test_invalid_cells_never_shown_nor_scored_and_hidden_cells_zeroed(config: MaskConfig):
    batch = make_batch(seed=5)
    batch["agent_states"][~batch["agent_valid"]] = float("nan")  # must never leak
    out = Masker(config, seed=7)(batch, epoch=2)
    valid = batch["agent_valid"]
    assert out["shown"].dtype == torch.bool and out["shown"].shape == valid.shape
    assert not bool((out["shown"] & ~valid).any())
    assert not bool((out["target_mask"] & ~valid).any())
    assert bool((out["input_states"][~out["shown"]] == 0).all())
    assert torch.equal(out["input_states"][out["shown"]], out["agent_states"][out["shown"]])
    if config.target_policy == "hidden":
        assert torch.equal(out["target_mask"], valid & ~out["shown"] & out["agent_mask"][..., None])  # agents with a shown cell only
    else:
        assert torch.equal(out["target_mask"], valid & out["agent_mask"][..., None])
    # a new dict; the ground truth is left as it was
    assert out is not batch and "shown" not in batch
    assert out["agent_valid"] is batch["agent_valid"]  # agent_states move with the frame (rmp.masking.reframe)


def test_apply_mask_and_loss_target_directly():
    states = torch.ones(1, 2, 3, 7)
    valid = torch.tensor([[[True, True, False], [True, False, True]]])
    shown = torch.tensor([[[True, False, True], [False, False, True]]])
    visible, blanked = apply_mask(states, valid, shown)
    assert torch.equal(visible, torch.tensor([[[True, False, False], [False, False, True]]]))
    assert torch.equal(blanked[..., 0], visible.float())
    assert torch.equal(loss_target(valid, visible, "hidden"), torch.tensor([[[False, True, False], [True, False, False]]]))
    assert torch.equal(loss_target(valid, visible, "all"), valid)
    with pytest.raises(ValueError):
        loss_target(valid, visible, "some")


def test_composition_always_show_ego_and_profile_on_task():
    batch = make_batch(seed=2)
    n, t = batch["agent_valid"].shape[1:]
    ego_row = torch.zeros_like(batch["agent_valid"])
    ego_row[torch.arange(len(ego_row)), batch["ego_index"]] = True
    out = Masker(MaskConfig(profile="pointwise", ratio=0.75, always_show_ego=True))(batch)
    assert torch.equal(out["shown"] & ego_row, batch["agent_valid"] & ego_row)
    plain = Masker(MaskConfig(profile="pointwise", ratio=0.75))(batch)
    assert torch.equal(out["shown"] & ~ego_row, plain["shown"] & ~ego_row)
    # a profile AND a task: hidden where either hides
    both = Masker(MaskConfig(task="motion", profile="pointwise", ratio=0.75, profile_on_task=True))(batch)
    task_only = motion_mask(batch["history_steps"], n, t)
    assert torch.equal(both["shown"], plain["shown"] & task_only)


def test_always_show_ego_under_occlusion_shows_the_labels_observer():
    """Under the occlusion task the ego is whoever the labels are seen from (``occlusion_ego``, a
    view other than the cache's ego), not ``ego_index``; an observer cut off or absent shows no row."""
    batch = make_batch(seed=4)
    b, n, t = batch["agent_valid"].shape
    observer = (batch["ego_index"] + 1) % (n - 1)  # another row than the cache's ego, never padding
    observer[0], observer[1] = n + 3, -1  # cut off by max_agents / a view without an observer
    batch["occlusion_ego"] = observer
    config = MaskConfig(task="occlusion", always_show_ego=True)
    out = Masker(config)(batch)
    plain = Masker(MaskConfig(task="occlusion"))(batch)
    rows = torch.arange(n)[None, :, None]
    observer_row = (rows == observer[:, None, None]).expand(b, n, t)
    assert torch.equal(out["shown"] & observer_row, batch["agent_valid"] & observer_row)  # every valid cell, future too
    assert torch.equal(out["shown"] & ~observer_row, plain["shown"] & ~observer_row)  # the cache's ego is not shown whole
    assert torch.equal(out["shown"][:2], plain["shown"][:2])
    # without labels' observer, and for other tasks, the cache's ego as before
    motion = Masker(MaskConfig(task="motion", always_show_ego=True))(batch)
    ego_row = (rows == batch["ego_index"][:, None, None]).expand(b, n, t)
    assert torch.equal(motion["shown"] & ego_row, batch["agent_valid"] & ego_row)
    del batch["occlusion_ego"]
    assert torch.equal(Masker(config).shown_ego(batch), batch["ego_index"])


def test_config_rejects_bad_values():
    for bad in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValueError):
            MaskConfig(ratio=bad)
    MaskConfig(task="motion", ratio=0.0)  # tasks draw nothing, so the ratio is not used
    with pytest.raises(ValueError):
        MaskConfig(task="forecast")
    with pytest.raises(ValueError):
        MaskConfig(profile="blockwise")
    with pytest.raises(ValueError):
        MaskConfig(target_policy="visible")
    with pytest.raises(KeyError, match="index"):
        Masker()({key: value for key, value in make_batch().items() if key != "index"})


# ----------------------------------------------------------------------------- reproducibility


@pytest.mark.parametrize("profile", PROFILES)
def test_same_seed_same_masks_other_seed_or_epoch_other_masks(profile: str):
    batch = make_batch(seed=3)
    masker = Masker(MaskConfig(profile=profile, ratio=0.5), seed=11)
    first = masker(batch, epoch=4)["shown"]
    assert torch.equal(first, Masker(MaskConfig(profile=profile, ratio=0.5), seed=11)(batch, epoch=4)["shown"])
    assert not torch.equal(first, masker(batch, epoch=5)["shown"])
    assert not torch.equal(first, Masker(MaskConfig(profile=profile, ratio=0.5), seed=12)(batch, epoch=4)["shown"])


@pytest.mark.parametrize("profile", PROFILES)
def test_sample_mask_is_independent_of_its_batch(profile: str):
    big = make_batch(batch_size=12, num_agents=6, seed=9)
    masker = Masker(MaskConfig(profile=profile, ratio=0.5), seed=1)
    reference = masker(big, epoch=3)["shown"]
    order = torch.tensor([7, 2, 11, 0])
    small = {key: value[order] for key, value in big.items()}
    assert torch.equal(masker(small, epoch=3)["shown"], reference[order])
    # fewer agent rows loaded (a smaller max_agents): the rows kept get the same mask
    fewer = {key: (value[:, :4] if value.dim() >= 3 else value) for key, value in big.items()}
    fewer["ego_index"] = torch.clamp(fewer["ego_index"], max=3)
    assert torch.equal(masker(fewer, epoch=3)["shown"], reference[:, :4])


def test_loader_batches_get_per_sample_masks(synthetic_root):
    dataset = ScenarioDataset(synthetic_root / "train", max_agents=8, max_polylines=4)
    masker = Masker(MaskConfig(profile="patchwise", ratio=0.5), seed=5, time_step=dataset.time_step)
    together = masker(dataset.__getitems__([3, 41, 17, 88]), epoch=1)["shown"]
    alone = masker(dataset.__getitems__([17]), epoch=1)["shown"]
    other_batch = masker(dataset.__getitems__([88, 17, 0]), epoch=1)["shown"]
    assert torch.equal(together[2], alone[0]) and torch.equal(together[2], other_batch[1])


# ----------------------------------------------------------------------------- figure


def test_plot_masks_writes_pngs(synthetic_root, tmp_path):
    import argparse

    from rmp.plots import masks as plots

    parser = argparse.ArgumentParser()
    plots.add_arguments(parser)
    args = parser.parse_args(["--data", str(synthetic_root), "--split", "val", "--index", "3", "--ratio", "0.25",
                              "--out", str(tmp_path / "p.png")])
    assert plots.run(args) == 0
    out = plots.plot_masks(synthetic_root / "val", 3, 0.5, tmp_path / "t.png", task=True, max_agents=6)
    for path in (tmp_path / "p.png", out):
        assert path.stat().st_size > 10_000


def test_dataclass_fields_match_the_documented_api():
    names = [field.name for field in dataclasses.fields(MaskConfig)]
    assert names[:7] == ["task", "profile", "ratio", "patch_seconds", "target_policy", "always_show_ego", "hide_out_of_view"]
