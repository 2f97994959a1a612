"""Scene-level hypotheses from marginal modes: rmp.scene_modes."""

import itertools

import pytest
import torch

from rmp.scene_modes import combine_marginals, gather_scene_modes, rank_pairing


def straight(endpoints: torch.Tensor, steps: int = 5) -> torch.Tensor:
    """[B, K, N, 2] endpoints -> [B, K, N, T, 2] straight lines from the origin."""
    fraction = torch.linspace(1.0 / steps, 1.0, steps)
    return endpoints[..., None, :] * fraction[:, None]


def scene_min_fde(loc: torch.Tensor, truth: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
    """[B, J, N, T, 2], truth endpoints [B, N, 2] -> per scene min over hypotheses of the mean endpoint error."""
    error = (loc[..., -1, :] - truth[:, None]).norm(dim=-1)  # [B, J, N]
    weight = agents.float()[:, None]
    return ((error * weight).sum(-1) / weight.sum(-1)).amin(dim=1)


def two_bimodal_agents():
    """Two agents, each going left or right with probability 0.5 (modes 0 and 1), its other two modes
    copies of mode 0 with probability 0: four possible scenes, and the rank pairing covers two."""
    left, right = torch.tensor([-10.0, 20.0]), torch.tensor([10.0, 20.0])
    per_agent = torch.stack([left, right, left, left])  # [K, 2]
    endpoints = per_agent[None, :, None].expand(1, 4, 2, 2).clone()  # [B, K, N, 2]
    endpoints[:, :, 1, 0] += 100.0  # the second agent elsewhere
    probabilities = torch.tensor([0.5, 0.5, 0.0, 0.0]).expand(1, 2, 4)  # [B, N, K]
    return straight(endpoints), probabilities, torch.ones(1, 2, dtype=torch.bool)


def test_two_uncertain_agents_get_all_four_pairings_where_the_rank_pairing_gets_two():
    loc, probabilities, agents = two_bimodal_agents()
    combined = combine_marginals(loc, probabilities, agents, generator=torch.Generator().manual_seed(0))
    direction = {0: "left", 1: "right", 2: "left", 3: "left"}  # modes 2 and 3 are copies of mode 0
    pairs = {tuple(direction[int(m)] for m in row) for row in combined["combination"][0]}
    assert pairs == set(itertools.product(("left", "right"), repeat=2))
    ranked = gather_scene_modes(loc, rank_pairing(probabilities))
    for first, second in itertools.product((0, 1), repeat=2):  # every scene that can happen
        truth = torch.stack([loc[0, first, 0, -1], loc[0, second, 1, -1]])[None]  # [1, N, 2]
        assert float(scene_min_fde(combined["loc"], truth, agents)) == pytest.approx(0.0, abs=1e-5)
        expected = 0.0 if first == second else 10.0  # half the scenes: one agent 20 m off
        assert float(scene_min_fde(ranked, truth, agents)) == pytest.approx(expected, abs=1e-4)
    # each pairing wins about a quarter of the draws; the two unused hypotheses only the smoothing
    top = combined["probabilities"][0].sort(descending=True).values
    assert top[:4].sum() == pytest.approx(1.0, abs=0.02) and (top[:4] - 0.25).abs().max() < 0.08
    assert combined["probabilities"].sum() == pytest.approx(1.0, abs=1e-5)


def test_one_agent_keeps_its_own_modes_and_their_probabilities():
    torch.manual_seed(0)
    loc = torch.randn(1, 6, 3, 8, 2).cumsum(3) * 3
    probabilities = torch.tensor([0.4, 0.25, 0.15, 0.1, 0.06, 0.04]).expand(1, 3, 6)
    agents = torch.tensor([[True, False, False]])
    combined = combine_marginals(loc, probabilities, agents, samples=4096, generator=torch.Generator().manual_seed(1))
    assert sorted(combined["combination"][0, :, 0].tolist()) == list(range(6))  # a permutation of its modes
    order = combined["combination"][0, :, 0]
    assert torch.allclose(combined["probabilities"][0], probabilities[0, 0, order], atol=0.03)
    assert torch.equal(combined["loc"][0, :, 0], loc[0, order, 0])


def test_agents_outside_the_set_do_not_change_the_choice():
    torch.manual_seed(2)
    loc = torch.randn(4, 6, 5, 10, 2).cumsum(3)
    probabilities = torch.rand(4, 5, 6).softmax(-1)
    agents = torch.rand(4, 5) > 0.4
    agents[:, 0] = True
    first = combine_marginals(loc, probabilities, agents, generator=torch.Generator().manual_seed(3))
    scrambled = torch.where(agents[:, None, :, None, None], loc, torch.randn_like(loc) * 50)
    second = combine_marginals(scrambled, probabilities, agents, generator=torch.Generator().manual_seed(3))
    assert torch.equal(first["combination"].masked_select(agents[:, None]), second["combination"].masked_select(agents[:, None]))
    assert torch.equal(first["probabilities"], second["probabilities"])
    # the agents outside keep their rank pairing
    ranked = rank_pairing(probabilities)
    assert torch.equal(first["combination"].masked_select(~agents[:, None]), ranked.masked_select(~agents[:, None]))


def test_no_scene_hypothesis_set_beats_each_agent_s_own_best_mode():
    """The bound the benchmark reports: a scene's joint minFDE >= the mean of its agents' own minFDE."""
    torch.manual_seed(4)
    loc = torch.randn(16, 6, 4, 10, 2).cumsum(3)
    probabilities = torch.rand(16, 4, 6).softmax(-1)
    agents = torch.ones(16, 4, dtype=torch.bool)
    truth = torch.randn(16, 4, 2) * 3
    combined = combine_marginals(loc, probabilities, agents, generator=torch.Generator().manual_seed(5))
    own_best = (loc[..., -1, :] - truth[:, None]).norm(dim=-1).amin(dim=1).mean(-1)  # [B]
    assert (scene_min_fde(combined["loc"], truth, agents) >= own_best - 1e-5).all()


def test_bad_shapes_are_clear_errors():
    loc, probabilities, agents = two_bimodal_agents()
    with pytest.raises(ValueError, match=r"probabilities must be \[B, N, K\]"):
        combine_marginals(loc, probabilities.transpose(1, 2), agents)
    with pytest.raises(ValueError, match="num_scene_modes must be in 1..4"):
        combine_marginals(loc, probabilities, agents, num_scene_modes=5)
    one = combine_marginals(loc, probabilities, agents, num_scene_modes=1, generator=torch.Generator().manual_seed(0))
    assert one["loc"].shape == (1, 1, 2, 5, 2) and float(one["probabilities"].sum()) == pytest.approx(1.0)
