"""``AutoBotLoss``: the AutoBots objective for mixtures of per-step distributions, as the released
AutoBots code computes it, each term selectable.

Terms, for one sample (a scene for joint models; an agent when each agent has its own modes, e.g.
AutoBot-Ego reconstructing every row in pretraining) with K modes, the predicted per-step
distribution of mode k (``likelihood='gaussian'``: bivariate Gaussian ``loc, scale, rho``;
``'laplace'``: independent Laplace in x and y with ``loc, scale``) and the target cells C
(``target_mask``):

* ``nll``      sum_k q_k * NLL_k. NLL_k = sum over steps t of the NLL of the target cells at t;
               for a joint model with ``agent_reduction='mean'`` (the reference) the agents' NLLs at
               step t are averaged over the agents with a target cell at t, with ``'sum'`` summed.
               The posterior q_k = softmax_k(log p_k - NLL_k) is computed *without gradient* (the
               E-step); p = softmax(mode_logits) the prior.
* ``kl``       KL(q || p) = sum_k q_k (log q_k - log p_k); trains the mode logits (weight 20).
               ``mode_target='best'`` replaces q here (not in ``nll``) by the one-hot of the mode
               with the least ADE + FDE, the mode ``ade_fde`` trains: the term becomes the
               cross-entropy -log p_best, so the probabilities rank the modes by the error the
               metrics pick the best mode by. ``'posterior'`` (the reference) keeps q.
* ``entropy``  ``entropy_target='gaussians'`` (the reference): the largest over modes of the
               Gaussians' differential entropy summed over the target steps (averaged over agents
               for joint models), *added* with weight 40, so each mode stays sharp instead of
               covering several. ``'modes'``: the entropy H(p) of the prior, *subtracted* (keeps the
               prior spread; an older variant of this project).
* ``ade_fde``  min over modes of (ADE + FDE) on the target cells, ADE the mean L2 error over each
               agent's target cells and FDE the error at its last one, averaged over the agents with
               a target cell; gradient through the best mode only. Weight 100, as the reference.
* ``score``    only for a model with a separate mode scorer (its output has ``prior_logits``, the
               AutoBots prior, beside the reported ``mode_logits``; AutoBot ``score_head``): the
               cross-entropy of ``mode_logits`` on the mode with the least FDE (the mean over the
               agents with a target cell of the error at each one's last target cell: the mode
               minFDE, MR and brier-minFDE pick), weight ``score_weight``. The other terms then use
               ``prior_logits`` as the prior, so they are the reference's.

``total = nll + kl_weight * kl +/- entropy_weight * entropy + ade_fde_weight * ade_fde
[+ score_weight * score]``.
A sample with no target cell contributes zero to every term and is left out of the mean.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

Reduction = Literal["mean", "sum", "none"]

_LOG_TWO_PI = math.log(2.0 * math.pi)


def bivariate_gaussian_nll(
    target: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, rho: torch.Tensor
) -> torch.Tensor:
    """-log N(target | loc, diag(scale) R(rho) diag(scale)) per point.

    ``target`` / ``loc`` / ``scale`` [..., 2] (metres), ``rho`` [...]; returns [...] (nats)::

        log(2 pi) + log sx + log sy + 0.5 log(1 - rho^2) + (dx^2 + dy^2 - 2 rho dx dy) / (2 (1 - rho^2))

    with dx = (x - mx) / sx, dy = (y - my) / sy.
    """
    normalised = (target - loc) / scale  # [..., 2]
    dx, dy = normalised[..., 0], normalised[..., 1]
    one_minus_rho2 = 1.0 - rho * rho
    quadratic = (dx * dx + dy * dy - 2.0 * rho * dx * dy) / (2.0 * one_minus_rho2)
    return _LOG_TWO_PI + torch.log(scale).sum(-1) + 0.5 * torch.log(one_minus_rho2) + quadratic


def bivariate_gaussian_entropy(scale: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Differential entropy of the bivariate Gaussian: 1 + log(2 pi) + log sx + log sy + 0.5 log(1 - rho^2)."""
    return 1.0 + _LOG_TWO_PI + torch.log(scale).sum(-1) + 0.5 * torch.log(1.0 - rho * rho)


def select_predicted_agents(
    prediction: dict[str, torch.Tensor], target: torch.Tensor, target_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Targets for the agents a model decodes: all rows (joint) or the focal row 0 (ego, N' = 1)."""
    decoded = prediction["loc"].shape[2]
    if target.shape[1] == decoded:
        return target, target_mask
    if decoded == 1:
        return target[:, :1], target_mask[:, :1]
    raise ValueError(f"prediction decodes {decoded} agents, targets have {target.shape[1]}")


def _reduce(value: torch.Tensor, has_target: torch.Tensor, reduction: Reduction) -> torch.Tensor:
    value = torch.where(has_target, value, torch.zeros((), dtype=value.dtype, device=value.device))  # [B]
    if reduction == "none":
        return value
    if reduction == "sum":
        return value.sum()
    return value.sum() / has_target.sum().clamp(min=1)


def laplace_nll(target: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """-log of independent Laplace densities in x and y, summed: ``[..., 2]`` inputs -> ``[...]`` (nats)."""
    return (torch.log(2.0 * scale) + (target - loc).abs() / scale).sum(-1)


def fold_agent_modes(
    prediction: dict[str, torch.Tensor], target: torch.Tensor, target_mask: torch.Tensor
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Per-agent modes (``mode_logits`` [B, N, K]) -> one sample per agent: [B * N, K, 1, T, ...]."""
    loc = prediction["loc"]
    batch, modes, agents, steps = loc.shape[:4]
    folded = {
        key: prediction[key].transpose(1, 2).reshape(batch * agents, modes, 1, steps, *prediction[key].shape[4:])
        for key in ("loc", "scale", "rho")
        if key in prediction
    }
    for key in ("mode_logits", "prior_logits"):
        if key in prediction:
            folded[key] = prediction[key].reshape(batch * agents, modes)
    return folded, target.reshape(batch * agents, 1, steps, -1), target_mask.reshape(batch * agents, 1, steps)


class AutoBotLoss(nn.Module):
    """The AutoBots mixture loss (see the module docstring).

    ``forward(prediction, target [B, N, T, 2], target_mask [B, N, T])``: ``prediction`` is the
    model output (``loc``, ``scale`` [B, K, N', T, 2], ``rho`` [B, K, N', T] for Gaussians,
    ``mode_logits`` [B, K] or per agent [B, N', K]); with N' = 1 (ego) the focal row 0 of the
    targets is used. Returns a dict of ``total``, ``nll``, ``kl``, ``entropy``, ``ade_fde`` (+ ``score``; each
    reduced by ``reduction``; ``'none'`` gives [B], or [B * N] with per-agent modes) and the detached
    ``posterior``.
    """

    def __init__(
        self,
        kl_weight: float = 20.0,
        entropy_weight: float = 40.0,
        ade_fde_weight: float = 100.0,
        entropy_target: Literal["gaussians", "modes"] = "gaussians",
        likelihood: Literal["gaussian", "laplace"] = "gaussian",
        agent_reduction: Literal["mean", "sum"] = "mean",
        mode_target: Literal["posterior", "best"] = "posterior",
        score_weight: float = 1.0,
        reduction: Reduction = "mean",
    ):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if entropy_target not in ("modes", "gaussians"):
            raise ValueError(f"entropy_target must be 'modes' or 'gaussians', got {entropy_target!r}")
        if likelihood not in ("gaussian", "laplace"):
            raise ValueError(f"likelihood must be 'gaussian' or 'laplace', got {likelihood!r}")
        if agent_reduction not in ("mean", "sum"):
            raise ValueError(f"agent_reduction must be 'mean' or 'sum', got {agent_reduction!r}")
        if mode_target not in ("posterior", "best"):
            raise ValueError(f"mode_target must be 'posterior' or 'best', got {mode_target!r}")
        self.mode_target = mode_target
        self.score_weight = score_weight
        self.kl_weight = kl_weight
        self.entropy_weight = entropy_weight
        self.ade_fde_weight = ade_fde_weight
        self.entropy_target = entropy_target
        self.likelihood = likelihood
        self.agent_reduction = agent_reduction
        self.reduction: Reduction = reduction

    def forward(
        self, prediction: dict[str, torch.Tensor], target: torch.Tensor, target_mask: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        target, target_mask = select_predicted_agents(prediction, target, target_mask)
        if prediction["mode_logits"].ndim == 3:
            prediction, target, target_mask = fold_agent_modes(prediction, target, target_mask)
        loc = prediction["loc"].float()  # [B, K, N, T, 2]
        scale = prediction["scale"].float()
        rho = prediction["rho"].float() if "rho" in prediction else torch.zeros_like(scale[..., 0])  # [B, K, N, T]
        scored = "prior_logits" in prediction  # a separate scorer reports mode_logits (see ``score``)
        log_prior = F.log_softmax(prediction["prior_logits" if scored else "mode_logits"].float(), dim=-1)  # [B, K]
        target = target[:, None, ..., :2].float()  # [B, 1, N, T, 2]
        cells = target_mask[:, None].to(loc.dtype)  # [B, 1, N, T]
        # cells outside the target get the mean as target: finite, then zeroed by the mask
        target = torch.where(target_mask[:, None, ..., None], target, loc.detach())

        if self.likelihood == "gaussian":
            cell_nll = bivariate_gaussian_nll(target, loc, scale, rho) * cells  # [B, K, N, T]
        else:
            cell_nll = laplace_nll(target, loc, scale) * cells
        if self.agent_reduction == "mean":  # per step, the mean over the agents with a target there
            active = cells.sum(dim=2).clamp(min=1)  # [B, 1, T]
            mode_nll = (cell_nll.sum(dim=2) / active).sum(-1)  # [B, K]
        else:
            mode_nll = cell_nll.sum(dim=(2, 3))  # [B, K]
        with torch.no_grad():
            log_posterior = F.log_softmax(log_prior - mode_nll, dim=-1)  # [B, K]
            posterior = log_posterior.exp()
        nll = (posterior * mode_nll).sum(-1)  # [B]
        mode_ade, mode_fde = _mode_ade_fde(loc, target, target_mask)  # [B, K] each
        per_mode_error = mode_ade + mode_fde
        if self.mode_target == "best":  # -log p of the mode with the least ADE + FDE
            kl = -log_prior.gather(-1, per_mode_error.detach().argmin(dim=-1, keepdim=True)).squeeze(-1)  # [B]
        else:
            kl = (posterior * (log_posterior - log_prior)).sum(-1)  # [B]
        if self.entropy_target == "modes":
            entropy = -(log_prior.exp() * log_prior).sum(-1)  # [B]
            entropy_sign = -1.0
        else:
            gaussian = (bivariate_gaussian_entropy(scale, rho) * cells).sum(-1)  # [B, K, N], over steps
            has_cells = target_mask.any(-1)[:, None].to(loc.dtype)  # [B, 1, N]
            per_mode = (gaussian * has_cells).sum(-1) / has_cells.sum(-1).clamp(min=1)  # [B, K], mean over agents
            entropy = per_mode.amax(dim=-1)  # [B]
            entropy_sign = 1.0
        ade_fde = per_mode_error.amin(dim=-1)  # [B]

        has_target = target_mask.flatten(1).any(dim=1)  # [B]
        terms = {
            "nll": _reduce(nll, has_target, self.reduction),
            "kl": _reduce(kl, has_target, self.reduction),
            "entropy": _reduce(entropy, has_target, self.reduction),
            "ade_fde": _reduce(ade_fde, has_target, self.reduction),
        }
        terms["total"] = (
            terms["nll"]
            + self.kl_weight * terms["kl"]
            + entropy_sign * self.entropy_weight * terms["entropy"]
            + self.ade_fde_weight * terms["ade_fde"]
        )
        if scored:
            best = mode_fde.detach().argmin(dim=-1)  # [B]
            score = F.cross_entropy(prediction["mode_logits"].float(), best, reduction="none")  # [B]
            terms["score"] = _reduce(score, has_target, self.reduction)
            terms["total"] = terms["total"] + self.score_weight * terms["score"]
        terms["posterior"] = posterior
        return terms


def _mode_ade_fde(loc: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE and FDE of each mode on the target cells, each the mean over the agents with a target cell:
    loc [B, K, N, T, 2], target [B, 1, N, T, 2] -> ([B, K], [B, K])."""
    distance = torch.linalg.vector_norm(loc - target, dim=-1)  # [B, K, N, T]
    cells = target_mask.to(loc.dtype)  # [B, N, T]
    counts = cells.sum(-1)  # [B, N]
    has_cells = counts > 0  # [B, N]
    ade = (distance * cells[:, None]).sum(-1) / counts.clamp(min=1)[:, None]  # [B, K, N]
    steps = torch.arange(target_mask.shape[-1], device=loc.device)
    last = torch.where(target_mask, steps, -1).amax(-1).clamp(min=0)  # [B, N], last target step
    fde = distance.gather(-1, last[:, None, :, None].expand(-1, distance.shape[1], -1, 1)).squeeze(-1)  # [B, K, N]
    agents = has_cells.to(loc.dtype)[:, None]  # [B, 1, N]
    count = agents.sum(-1).clamp(min=1)  # [B, 1]
    return (ade * agents).sum(-1) / count, (fde * agents).sum(-1) / count  # [B, K], [B, K]
