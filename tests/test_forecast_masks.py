"""The forecast-like pretraining profiles: ``suffix`` (a random "now" per agent row) and ``long_patch``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rmp.data.synthetic import random_scenario
from rmp.experiments.spec import PROFILES as STUDY_PROFILES
from rmp.masking import (
    PROFILES,
    MaskConfig,
    Masker,
    hidden_ratio,
    patch_layout,
    suffix_lengths,
    suffix_mask,
)
from tests.test_masking import make_batch

RATIOS = (0.25, 0.5, 0.75)
NEW_PROFILES = ("suffix", "long_patch")


def suffix_step_rates(num_steps: int, ratio: float) -> torch.Tensor:
    """P(step t hidden) under ``suffix_lengths``, from its definition: length = floor(X + U), X
    uniform on [m - w, m + w] (m = ratio * T, w = min(m - 1, T - 1 - m)), U uniform on [0, 1). Step t
    is hidden iff length >= T - t, i.e. X + U >= T - t, which for a given X has probability
    clip(X + 1 - (T - t), 0, 1): integrated over X here on a fine midpoint grid. [T] float64."""
    mean = ratio * num_steps
    half_width = min(mean - 1, num_steps - 1 - mean)
    x = mean - half_width + 2 * half_width * (np.arange(200_000) + 0.5) / 200_000
    needed = num_steps - np.arange(num_steps)  # the length that hides step t
    return torch.from_numpy(np.clip(x[None] + 1 - needed[:, None], 0, 1).mean(axis=1))


def test_the_new_profiles_are_options_of_masks_and_studies():
    assert set(NEW_PROFILES) <= set(PROFILES)
    assert set(STUDY_PROFILES) == set(PROFILES)  # every mask profile can be a study's ablation axis
    for profile in NEW_PROFILES:
        assert MaskConfig(profile=profile, ratio=0.5).profile == profile


# ----------------------------------------------------------------------------- suffix


@pytest.mark.parametrize("num_steps", [14, 47, 50])
@pytest.mark.parametrize("ratio", RATIOS)
def test_suffix_hides_ratio_of_the_grid(num_steps: int, ratio: float):
    # one row = one independent draw of the cut (its own hash keys); its hidden share is length / T,
    # so the grid share over many rows is within a few standard errors of the ratio (4 SE: a
    # miss by chance has probability 6e-5, and the draws are fixed, so it passes or fails for good)
    index = torch.arange(2000)
    share = (~suffix_mask(index, 4, num_steps, ratio, seed=3, epoch=1)).to(torch.float64).mean(dim=-1).flatten()  # [rows]
    standard_error = float(share.std()) / math.sqrt(len(share))
    assert standard_error < 0.004
    assert abs(float(share.mean()) - ratio) < 4 * standard_error, (float(share.mean()), standard_error)
    # the length is the one the mask hides, in [1, T - 1]
    length = suffix_lengths(index, 4, num_steps, ratio, seed=3, epoch=1)
    assert int(length.min()) >= 1 and int(length.max()) <= num_steps - 1
    assert torch.equal((~suffix_mask(index, 4, num_steps, ratio, seed=3, epoch=1)).sum(-1), length)


@pytest.mark.parametrize("ratio", RATIOS)
def test_suffix_hides_each_step_at_the_rate_its_definition_gives(ratio: float):
    num_steps, draws = 23, 20
    index = torch.arange(500)
    hidden = torch.stack([~suffix_mask(index, 4, num_steps, ratio, seed=0, epoch=e) for e in range(draws)])
    per_step = hidden.to(torch.float64).mean(dim=(0, 1, 2))  # [T]
    expected = suffix_step_rates(num_steps, ratio)
    assert float(expected[0]) == 0.0 and float(expected[-1]) == 1.0
    assert abs(float(expected.mean()) - ratio) < 1e-4  # the definition's mean is the ratio
    rows = hidden.shape[0] * hidden.shape[1] * hidden.shape[2]
    bound = 4.5 * torch.sqrt(expected * (1 - expected) / rows) + 1e-4
    assert bool(((per_step - expected).abs() <= bound).all()), (per_step - expected).abs().max()


@pytest.mark.parametrize("ratio", RATIOS)
def test_suffix_share_of_valid_cells_follows_from_validity(ratio: float):
    # the cut never looks at validity, so the share of valid cells hidden is sum_t p(t) v(t) / sum_t v(t)
    # (v(t): valid cells at step t): the ratio when validity is spread evenly over time, less when
    # validity thins out towards the end. make_batch's tracks end anywhere in the second half, so
    # the last steps are rarely valid: 25 % hides 18 % of the valid cells there
    batch = make_batch(batch_size=64, num_agents=8, num_steps=47, seed=1)
    valid = batch["agent_valid"]
    masker = Masker(MaskConfig(profile="suffix", ratio=ratio), seed=3)
    per_sample = torch.cat([hidden_ratio(masker.profile_mask(batch, epoch), valid) for epoch in range(40)])
    per_step_valid = valid.to(torch.float64).sum(dim=(0, 1))  # [T]
    expected = float((suffix_step_rates(47, ratio) * per_step_valid).sum() / per_step_valid.sum())
    standard_error = float(per_sample.std()) / math.sqrt(len(per_sample))
    assert abs(float(per_sample.mean()) - expected) < 4 * standard_error, (float(per_sample.mean()), expected)
    # the synthetic scenarios' tracks (30 % start late, 30 % end early in the future): within 1 point
    synthetic = np.stack([random_scenario(seed, num_polylines=1, points=2).valid for seed in range(200)])
    per_step_valid = torch.from_numpy(synthetic.sum(axis=(0, 1)).astype(np.float64))
    assert abs(float((suffix_step_rates(50, ratio) * per_step_valid).sum() / per_step_valid.sum()) - ratio) < 0.01


def test_suffix_every_hidden_cell_of_a_row_comes_after_every_shown_one():
    batch = make_batch(batch_size=32, seed=4)
    valid = batch["agent_valid"]
    steps = torch.arange(valid.shape[-1])
    for ratio in RATIOS:
        masker = Masker(MaskConfig(profile="suffix", ratio=ratio), seed=2)
        grid = masker.profile_mask(batch, epoch=1)  # before validity: a prefix shown, the rest hidden
        assert not bool((grid[..., 1:] & ~grid[..., :-1]).any())  # never hidden -> shown along time
        assert bool(grid[..., 0].all()) and not bool(grid[..., -1].any())
        out = masker(batch, epoch=1)
        shown, hidden = out["shown"], valid & ~out["shown"]
        last_shown = torch.where(shown, steps, -1).amax(dim=-1)  # [B, N]
        first_hidden = torch.where(hidden, steps, valid.shape[-1]).amin(dim=-1)
        assert bool((last_shown < first_hidden).all())


@pytest.mark.parametrize("policy", ["hidden", "all"])
def test_suffix_keeps_a_shown_and_a_scored_cell_on_rows_valid_at_both_ends(policy: str):
    # the promise: step 0 is always shown and step T - 1 always hidden, so a row valid at step 0
    # exists for the model, and one valid at both ends (the focal agent here) always has a target
    batch = make_batch(batch_size=32, seed=6)
    valid = batch["agent_valid"]
    for ratio in RATIOS:
        out = Masker(MaskConfig(profile="suffix", ratio=ratio, target_policy=policy), seed=1)(batch, epoch=3)
        starts_valid = valid[..., 0]
        assert bool(out["shown"].any(dim=-1)[starts_valid].all())
        both_ends = valid[..., 0] & valid[..., -1]
        assert bool(both_ends[:, 0].all())  # the focal row of make_batch is complete
        assert bool(out["target_mask"].any(dim=-1)[both_ends].all())
        assert bool(out["target_mask"][:, 0, -1].all())


def test_suffix_refuses_a_ratio_that_cannot_keep_a_shown_and_a_hidden_step():
    index = torch.arange(4)
    with pytest.raises(ValueError, match="ratio \\* T"):
        suffix_mask(index, 2, 3, 0.25)  # 0.75 hidden steps expected: below one
    with pytest.raises(ValueError, match="ratio \\* T"):
        suffix_mask(index, 2, 4, 0.8)  # 3.2 hidden steps: more than T - 1
    assert bool((~suffix_mask(index, 2, 4, 0.75)).sum(-1).eq(3).all())  # m = T - 1: no spread left


# ----------------------------------------------------------------------------- long_patch


def test_long_patch_uses_its_own_patch_seconds():
    masker = Masker(MaskConfig(profile="long_patch"), time_step=0.1)
    assert (masker.min_long_patch_steps, masker.max_long_patch_steps) == (15, 30)
    assert (masker.min_patch_steps, masker.max_patch_steps) == (5, 10)  # patchwise keeps its own
    assert (Masker(MaskConfig(profile="long_patch"), time_step=0.5).min_long_patch_steps,
            Masker(MaskConfig(profile="long_patch"), time_step=0.5).max_long_patch_steps) == (3, 6)
    custom = Masker(MaskConfig(profile="long_patch", long_patch_seconds=[2.0, 2.5]), time_step=0.1)
    assert (custom.min_long_patch_steps, custom.max_long_patch_steps) == (20, 25)
    with pytest.raises(ValueError):
        MaskConfig(profile="long_patch", long_patch_seconds=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError):
        Masker(MaskConfig(profile="long_patch", long_patch_seconds=(3.0, 1.5)))


def test_long_patch_is_constant_within_each_long_patch():
    batch = make_batch(batch_size=64, num_agents=6, num_steps=50, seed=2)
    masker = Masker(MaskConfig(profile="long_patch", ratio=0.5), seed=4)
    shown = masker.profile_mask(batch, epoch=1)
    patch_id, size = patch_layout(batch["index"], 6, 50, 15, 30, seed=4, epoch=1)
    assert int(size.min()) >= 15 and int(size.max()) <= 30
    same_patch = patch_id[..., 1:] == patch_id[..., :-1]
    assert bool((shown[..., 1:] == shown[..., :-1])[same_patch].all())
    assert bool((shown[..., 1:] != shown[..., :-1])[~same_patch].any())


@pytest.mark.parametrize("ratio", RATIOS)
def test_long_patch_hides_ratio_of_the_valid_cells(ratio: float):
    # each patch is hidden with probability ratio, so each cell is, whatever the validity: the
    # share of valid cells hidden is the ratio in expectation. Long patches make per-sample shares
    # spread more (few decisions per row), hence more draws than the other profiles' tests
    batch = make_batch(batch_size=64, num_agents=8, num_steps=47, seed=1)
    masker = Masker(MaskConfig(profile="long_patch", ratio=ratio), seed=3)
    per_sample = torch.cat([hidden_ratio(masker.profile_mask(batch, epoch), batch["agent_valid"]) for epoch in range(80)])
    standard_error = float(per_sample.std()) / math.sqrt(len(per_sample))
    assert standard_error < 0.004
    assert abs(float(per_sample.mean()) - ratio) < 4 * standard_error, (float(per_sample.mean()), standard_error)


# ----------------------------------------------------------------------------- both profiles


@pytest.mark.parametrize("profile", NEW_PROFILES)
@pytest.mark.parametrize("policy", ["hidden", "all"])
def test_targets_stay_inside_validity_under_both_policies(profile: str, policy: str):
    batch = make_batch(seed=5)
    batch["agent_states"][~batch["agent_valid"]] = float("nan")  # must never leak
    valid = batch["agent_valid"]
    out = Masker(MaskConfig(profile=profile, ratio=0.75, target_policy=policy), seed=7)(batch, epoch=2)
    assert not bool((out["shown"] & ~valid).any()) and not bool((out["target_mask"] & ~valid).any())
    assert bool((out["input_states"][~out["shown"]] == 0).all()) and not bool(out["input_states"].isnan().any())
    known = out["agent_mask"][..., None]
    expected = valid & ~out["shown"] & known if policy == "hidden" else valid & known
    assert torch.equal(out["target_mask"], expected)
    assert bool(out["target_mask"].any())


@pytest.mark.parametrize("profile", NEW_PROFILES)
def test_masks_are_a_function_of_seed_epoch_and_sample_index(profile: str):
    # what a resumed run relies on: the same (seed, epoch, index) gives the same mask in any batch
    big = make_batch(batch_size=12, num_agents=6, num_steps=50, seed=9)
    masker = Masker(MaskConfig(profile=profile, ratio=0.5), seed=1)
    reference = masker(big, epoch=3)["shown"]
    assert torch.equal(reference, Masker(MaskConfig(profile=profile, ratio=0.5), seed=1)(big, epoch=3)["shown"])
    order = torch.tensor([7, 2, 11, 0])
    assert torch.equal(masker({key: value[order] for key, value in big.items()}, epoch=3)["shown"], reference[order])
    fewer = {key: (value[:, :4] if value.dim() >= 3 else value) for key, value in big.items()}
    fewer["ego_index"] = torch.clamp(fewer["ego_index"], max=3)
    assert torch.equal(masker(fewer, epoch=3)["shown"], reference[:, :4])
    assert not torch.equal(reference, masker(big, epoch=4)["shown"])
    assert not torch.equal(reference, Masker(MaskConfig(profile=profile, ratio=0.5), seed=2)(big, epoch=3)["shown"])
