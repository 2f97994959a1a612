"""AutoBotLoss against hand computation, and its edge cases."""

from __future__ import annotations

import math

import pytest
import torch

from rmp.losses import AutoBotLoss, bivariate_gaussian_nll


def _nll(x: float, y: float, mx: float, my: float, sx: float, sy: float, rho: float) -> float:
    dx, dy = (x - mx) / sx, (y - my) / sy
    quadratic = (dx * dx + dy * dy - 2 * rho * dx * dy) / (2 * (1 - rho * rho))
    return math.log(2 * math.pi) + math.log(sx) + math.log(sy) + 0.5 * math.log(1 - rho * rho) + quadratic


def _tiny_case() -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """One agent, two modes, two steps."""
    prediction = {
        "loc": torch.tensor([[[[[1.0, 0.0], [2.0, 0.0]]], [[[0.0, 0.0], [2.0, 1.0]]]]]),  # [1, 2, 1, 2, 2]
        "scale": torch.tensor([[[[[1.0, 1.0], [1.0, 2.0]]], [[[2.0, 1.0], [1.0, 1.0]]]]]),
        "rho": torch.tensor([[[[0.0, 0.5]], [[0.0, 0.0]]]]),  # [1, 2, 1, 2]
        "mode_logits": torch.tensor([[0.0, math.log(3.0)]]),  # prior (0.25, 0.75)
    }
    target = torch.tensor([[[[1.0, 0.0], [2.0, 1.0]]]])  # [1, 1, 2, 2]
    return prediction, target, torch.ones(1, 1, 2, dtype=torch.bool)


def _gaussian_entropy(sx: float, sy: float, rho: float) -> float:
    return 1 + math.log(2 * math.pi) + math.log(sx) + math.log(sy) + 0.5 * math.log(1 - rho * rho)


def test_loss_matches_the_reference_formula() -> None:
    """The released AutoBots objective: posterior-weighted NLL + 20 KL + 40 max_k summed Gaussian
    entropy + 100 min_k (ADE + FDE)."""
    prediction, target, mask = _tiny_case()
    terms = AutoBotLoss()(prediction, target, mask)

    mode_nll = [
        _nll(1, 0, 1, 0, 1, 1, 0.0) + _nll(2, 1, 2, 0, 1, 2, 0.5),
        _nll(1, 0, 0, 0, 2, 1, 0.0) + _nll(2, 1, 2, 1, 1, 1, 0.0),
    ]
    prior = [0.25, 0.75]
    unnormalised = [p * math.exp(-n) for p, n in zip(prior, mode_nll)]
    posterior = [u / sum(unnormalised) for u in unnormalised]
    nll = sum(q * n for q, n in zip(posterior, mode_nll))
    kl = sum(q * math.log(q / p) for q, p in zip(posterior, prior))
    entropy = max(
        _gaussian_entropy(1, 1, 0.0) + _gaussian_entropy(1, 2, 0.5),
        _gaussian_entropy(2, 1, 0.0) + _gaussian_entropy(1, 1, 0.0),
    )
    # mode 0 errors (0, 1): ADE 0.5 + FDE 1; mode 1 errors (1, 0): ADE 0.5 + FDE 0
    ade_fde = min(0.5 + 1.0, 0.5 + 0.0)
    total = nll + 20 * kl + 40 * entropy + 100 * ade_fde

    for name, expected in [("nll", nll), ("kl", kl), ("entropy", entropy), ("ade_fde", ade_fde), ("total", total)]:
        assert terms[name].item() == pytest.approx(expected, rel=1e-5, abs=1e-6), name
    torch.testing.assert_close(terms["posterior"], torch.tensor([posterior]))
    assert not terms["posterior"].requires_grad


def test_best_mode_target_is_the_cross_entropy_of_the_least_ade_fde_mode() -> None:
    prediction, target, mask = _tiny_case()
    prediction["mode_logits"] = prediction["mode_logits"].clone().requires_grad_(True)
    reference = AutoBotLoss()(prediction, target, mask)
    terms = AutoBotLoss(mode_target="best")(prediction, target, mask)
    # mode 1 has ADE + FDE 0.5 against mode 0's 1.5: the KL term becomes -log p_1 = -log 0.75
    assert terms["kl"].item() == pytest.approx(-math.log(0.75), rel=1e-6)
    for name in ("nll", "entropy", "ade_fde"):  # the posterior still weights the NLL
        assert terms[name].item() == pytest.approx(reference[name].item(), rel=1e-6), name
    torch.testing.assert_close(terms["posterior"], reference["posterior"])
    assert terms["total"].item() == pytest.approx(
        (reference["total"] - 20 * reference["kl"]).item() + 20 * -math.log(0.75), rel=1e-6)
    (gradient,) = torch.autograd.grad(terms["kl"], prediction["mode_logits"])
    torch.testing.assert_close(gradient, torch.tensor([[0.25, 0.75 - 1.0]]))  # softmax - one-hot
    with pytest.raises(ValueError, match="mode_target"):
        AutoBotLoss(mode_target="winner")


def test_score_term_is_the_cross_entropy_of_the_least_fde_mode() -> None:
    """A model with a separate scorer (prior_logits beside mode_logits): the posterior, KL and the
    other terms use the prior; the score term is -log p_score of the mode with the least FDE, which
    need not be the mode with the least ADE + FDE."""
    prediction, target, mask = _tiny_case()
    target = torch.tensor([[[[0.0, 0.0], [1.0, 0.0]]]])
    # mode 0 errors (0, 0.9): ADE + FDE 1.35, FDE 0.9; mode 1 errors (1.5, 0.5): 1.5, FDE 0.5
    prediction["loc"] = torch.tensor([[[[[0.0, 0.0], [1.0, 0.9]]], [[[1.5, 0.0], [1.0, 0.5]]]]])
    reference = AutoBotLoss()(prediction, target, mask)
    scored = dict(prediction, prior_logits=prediction["mode_logits"],
                  mode_logits=torch.tensor([[math.log(2.0), 0.0]], requires_grad=True))  # p_score (2/3, 1/3)
    for weight in (1.0, 0.5):
        terms = AutoBotLoss(score_weight=weight)(scored, target, mask)
        assert terms["score"].item() == pytest.approx(-math.log(1 / 3), rel=1e-6)
        for name in ("nll", "kl", "entropy", "ade_fde"):
            assert terms[name].item() == pytest.approx(reference[name].item(), rel=1e-6), name
        assert terms["total"].item() == pytest.approx(reference["total"].item() + weight * -math.log(1 / 3), rel=1e-6)
    assert AutoBotLoss(mode_target="best")(prediction, target, mask)["kl"].item() == pytest.approx(-math.log(0.25), rel=1e-6)
    # the reported logits enter the total through the score term only: weight x (softmax - one-hot)
    (gradient,) = torch.autograd.grad(terms["total"], scored["mode_logits"])
    torch.testing.assert_close(gradient, 0.5 * torch.tensor([[2 / 3, 1 / 3 - 1.0]]))
    assert "score" not in reference


def test_joint_nll_averages_over_the_agents_active_at_each_step() -> None:
    """Joint: per step, the NLL summed over the agents with a target there, divided by their count."""
    loc = torch.zeros(1, 1, 2, 2, 2)  # one mode, two agents, two steps
    scale = torch.ones(1, 1, 2, 2, 2)
    rho = torch.zeros(1, 1, 2, 2)
    prediction = {"loc": loc, "scale": scale, "rho": rho, "mode_logits": torch.zeros(1, 1)}
    target = torch.tensor([[[[1.0, 0.0], [0.0, 2.0]], [[3.0, 0.0], [9.0, 9.0]]]])  # [1, 2, 2, 2]
    mask = torch.tensor([[[True, True], [True, False]]])  # agent 1 has no target at step 1
    terms = AutoBotLoss()(prediction, target, mask)
    step0 = (_nll(1, 0, 0, 0, 1, 1, 0) + _nll(3, 0, 0, 0, 1, 1, 0)) / 2
    step1 = _nll(0, 2, 0, 0, 1, 1, 0) / 1
    assert terms["nll"].item() == pytest.approx(step0 + step1, rel=1e-6)
    summed = AutoBotLoss(agent_reduction="sum")(prediction, target, mask)
    assert summed["nll"].item() == pytest.approx(_nll(1, 0, 0, 0, 1, 1, 0) + _nll(3, 0, 0, 0, 1, 1, 0) + _nll(0, 2, 0, 0, 1, 1, 0), rel=1e-6)
    # entropy: per agent summed over its target steps, averaged over agents, max over modes
    assert terms["entropy"].item() == pytest.approx((2 * _gaussian_entropy(1, 1, 0) + _gaussian_entropy(1, 1, 0)) / 2, rel=1e-6)
    # ADE + FDE per agent, averaged over agents: agent 0 (1 + 2) / 2 + 2, agent 1: 3 + 3
    assert terms["ade_fde"].item() == pytest.approx(((1.5 + 2.0) + (3.0 + 3.0)) / 2, rel=1e-6)


def test_laplace_likelihood_and_per_agent_modes() -> None:
    prediction, target, mask = _tiny_case()
    laplace = AutoBotLoss(likelihood="laplace")(prediction, target, mask)
    mode0 = (math.log(2) + 0) + (math.log(2) + 0) + (math.log(2) + 0) + (math.log(4) + 0.5)
    mode1 = (math.log(4) + 0.5) + math.log(2) + math.log(2) + math.log(2)
    prior = [0.25, 0.75]
    unnormalised = [p * math.exp(-n) for p, n in zip(prior, (mode0, mode1))]
    posterior = [u / sum(unnormalised) for u in unnormalised]
    assert laplace["nll"].item() == pytest.approx(posterior[0] * mode0 + posterior[1] * mode1, rel=1e-5)
    # per-agent modes ([B, N, K]) are scored as one sample per agent
    per_agent = {**prediction, "mode_logits": prediction["mode_logits"][:, None]}
    folded = AutoBotLoss()(per_agent, target, mask)
    assert folded["total"].item() == pytest.approx(AutoBotLoss()(prediction, target, mask)["total"].item(), rel=1e-6)


def test_prior_entropy_variant() -> None:
    prediction, target, mask = _tiny_case()
    terms = AutoBotLoss(entropy_target="modes", ade_fde_weight=1.0)(prediction, target, mask)
    entropy = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    assert terms["entropy"].item() == pytest.approx(entropy, rel=1e-6)
    expected = terms["nll"] + 20 * terms["kl"] - 40 * terms["entropy"] + terms["ade_fde"]
    assert terms["total"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_nll_matches_torch_distributions() -> None:
    torch.manual_seed(0)
    loc, target = torch.randn(50, 2), torch.randn(50, 2)
    scale, rho = torch.rand(50, 2) + 0.2, torch.rand(50) * 1.8 - 0.9
    covariance = torch.stack(
        [
            torch.stack([scale[:, 0] ** 2, rho * scale[:, 0] * scale[:, 1]], -1),
            torch.stack([rho * scale[:, 0] * scale[:, 1], scale[:, 1] ** 2], -1),
        ],
        -2,
    )
    expected = -torch.distributions.MultivariateNormal(loc, covariance).log_prob(target)
    torch.testing.assert_close(bivariate_gaussian_nll(target, loc, scale, rho), expected, rtol=1e-4, atol=1e-4)


def test_joint_posterior_is_scene_level() -> None:
    torch.manual_seed(1)
    prediction = {
        "loc": torch.randn(1, 3, 2, 4, 2),
        "scale": torch.rand(1, 3, 2, 4, 2) + 0.5,
        "rho": torch.zeros(1, 3, 2, 4),
        "mode_logits": torch.randn(1, 3),
    }
    target = torch.randn(1, 2, 4, 2)
    mask = torch.rand(1, 2, 4) > 0.3
    terms = AutoBotLoss()(prediction, target, mask)
    cell = bivariate_gaussian_nll(target[:, None], prediction["loc"], prediction["scale"], prediction["rho"])
    mode_nll = (cell * mask[:, None]).sum((2, 3))  # one sum over both agents
    expected = torch.softmax(torch.log_softmax(prediction["mode_logits"], -1) - mode_nll, -1)
    torch.testing.assert_close(terms["posterior"], expected)


def test_no_target_cell_contributes_nothing() -> None:
    prediction, target, mask = _tiny_case()
    doubled = {key: torch.cat([value, value]).requires_grad_(True) for key, value in prediction.items()}
    masks = torch.cat([mask, torch.zeros_like(mask)])
    targets = torch.cat([target, torch.full_like(target, 1e6)])  # garbage where nothing is a target
    per_sample = AutoBotLoss(reduction="none")(doubled, targets, masks)
    single = AutoBotLoss()(prediction, target, mask)
    assert per_sample["total"].shape == (2,)
    assert per_sample["total"][1].item() == 0.0
    assert per_sample["total"][0].item() == pytest.approx(single["total"].item(), rel=1e-6)
    mean = AutoBotLoss()(doubled, targets, masks)
    assert mean["total"].item() == pytest.approx(single["total"].item(), rel=1e-6)

    empty = AutoBotLoss()(doubled, targets, torch.zeros_like(masks))
    assert empty["total"].item() == 0.0
    empty["total"].backward()
    assert all(torch.isfinite(value.grad).all() for value in doubled.values())


def test_reductions_and_ego_selection() -> None:
    prediction, target, mask = _tiny_case()
    crowd = torch.cat([target, torch.randn(1, 2, 2, 2) * 100], dim=1)  # focal row 0 + two others
    crowd_mask = torch.ones(1, 3, 2, dtype=torch.bool)
    ego = AutoBotLoss()(prediction, crowd, crowd_mask)
    focal = AutoBotLoss()(prediction, target, mask)
    assert ego["total"].item() == pytest.approx(focal["total"].item(), rel=1e-6)
    doubled = {key: torch.cat([value, value]) for key, value in prediction.items()}
    summed = AutoBotLoss(reduction="sum")(doubled, torch.cat([target, target]), torch.cat([mask, mask]))
    assert summed["nll"].item() == pytest.approx(2 * focal["nll"].item(), rel=1e-6)
    with pytest.raises(ValueError, match="reduction"):
        AutoBotLoss(reduction="median")  # type: ignore[arg-type]
