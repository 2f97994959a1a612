"""Training losses. ``AutoBotLoss``: the AutoBots objective for mixtures of per-step bivariate Gaussians.

Terms, for one sample (a scene for joint models, the focal agent for ego models) with K modes,
predicted Gaussians ``N(loc, scale, rho)`` per mode, agent and step, and the target cells C
(``target_mask``):

* ``nll``      sum_k q_k * NLL_k, with NLL_k = -sum_{c in C} log N(target_c | mode k) and the
               posterior q_k = softmax_k(log p_k - NLL_k) computed *without gradient* (the E-step),
               p = softmax(mode_logits) the prior. Joint: one mode for the whole scene, so NLL_k sums
               over all agents' target cells.
* ``kl``       KL(q || p) = sum_k q_k (log q_k - log p_k); trains the mode logits (weight 20).
* ``entropy``  the entropy H(p) of the prior; ``entropy_target='modes'`` *subtracts*
               ``entropy_weight * H(p)`` (weight 40), keeping the prior spread so every mode keeps
               being chosen by the posterior and trained. ``'gaussians'`` uses instead the term of
               the AutoBots code: it *adds* the largest, over modes, summed entropy of the predicted
               Gaussians on the target cells (sharper Gaussians, each covering one mode).
* ``ade_fde``  min over modes of (ADE + FDE) on the target cells, ADE the mean L2 error over the
               cells of each agent and FDE the error at its last target step, both averaged over the
               agents with a target cell; gradient flows through the best mode only.

``total = nll + kl_weight * kl -/+ entropy_weight * entropy + ade_fde_weight * ade_fde``.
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


class AutoBotLoss(nn.Module):
    """The AutoBots mixture loss (see the module docstring).

    ``forward(prediction, target [B, N, T, 2], target_mask [B, N, T])``: ``prediction`` is the
    model output (``loc``, ``scale`` [B, K, N', T, 2], ``rho`` [B, K, N', T], ``mode_logits`` [B, K]);
    with N' = 1 (ego) the focal row 0 of the targets is used. Returns a dict of ``total``, ``nll``,
    ``kl``, ``entropy``, ``ade_fde`` (each reduced by ``reduction``; ``'none'`` gives [B]) and the
    detached ``posterior`` [B, K].
    """

    def __init__(
        self,
        kl_weight: float = 20.0,
        entropy_weight: float = 40.0,
        ade_fde_weight: float = 1.0,
        entropy_target: Literal["modes", "gaussians"] = "modes",
        reduction: Reduction = "mean",
    ):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if entropy_target not in ("modes", "gaussians"):
            raise ValueError(f"entropy_target must be 'modes' or 'gaussians', got {entropy_target!r}")
        self.kl_weight = kl_weight
        self.entropy_weight = entropy_weight
        self.ade_fde_weight = ade_fde_weight
        self.entropy_target = entropy_target
        self.reduction: Reduction = reduction

    def forward(
        self, prediction: dict[str, torch.Tensor], target: torch.Tensor, target_mask: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        target, target_mask = select_predicted_agents(prediction, target, target_mask)
        loc = prediction["loc"].float()  # [B, K, N, T, 2]
        scale = prediction["scale"].float()
        rho = prediction["rho"].float()  # [B, K, N, T]
        log_prior = F.log_softmax(prediction["mode_logits"].float(), dim=-1)  # [B, K]
        target = target[:, None, ..., :2].float()  # [B, 1, N, T, 2]
        cells = target_mask[:, None].to(loc.dtype)  # [B, 1, N, T]
        # cells outside the target get the mean as target: finite, then zeroed by the mask
        target = torch.where(target_mask[:, None, ..., None], target, loc.detach())

        cell_nll = bivariate_gaussian_nll(target, loc, scale, rho) * cells  # [B, K, N, T]
        mode_nll = cell_nll.sum(dim=(2, 3))  # [B, K]
        with torch.no_grad():
            log_posterior = F.log_softmax(log_prior - mode_nll, dim=-1)  # [B, K]
            posterior = log_posterior.exp()
        nll = (posterior * mode_nll).sum(-1)  # [B]
        kl = (posterior * (log_posterior - log_prior)).sum(-1)  # [B]
        if self.entropy_target == "modes":
            entropy = -(log_prior.exp() * log_prior).sum(-1)  # [B]
            entropy_sign = -1.0
        else:
            gaussian = bivariate_gaussian_entropy(scale, rho) * cells  # [B, K, N, T]
            entropy = gaussian.sum(dim=(2, 3)).amax(dim=-1)  # [B]
            entropy_sign = 1.0
        ade_fde = _best_mode_ade_fde(loc, target, target_mask)  # [B]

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
        terms["posterior"] = posterior
        return terms


def _best_mode_ade_fde(loc: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor) -> torch.Tensor:
    """min over modes of (ADE + FDE) on the target cells: loc [B, K, N, T, 2], target [B, 1, N, T, 2] -> [B]."""
    distance = torch.linalg.vector_norm(loc - target, dim=-1)  # [B, K, N, T]
    cells = target_mask.to(loc.dtype)  # [B, N, T]
    counts = cells.sum(-1)  # [B, N]
    has_cells = counts > 0  # [B, N]
    ade = (distance * cells[:, None]).sum(-1) / counts.clamp(min=1)[:, None]  # [B, K, N]
    steps = torch.arange(target_mask.shape[-1], device=loc.device)
    last = torch.where(target_mask, steps, -1).amax(-1).clamp(min=0)  # [B, N], last target step
    fde = distance.gather(-1, last[:, None, :, None].expand(-1, distance.shape[1], -1, 1)).squeeze(-1)  # [B, K, N]
    agents = has_cells.to(loc.dtype)[:, None]  # [B, 1, N]
    per_mode = ((ade + fde) * agents).sum(-1) / agents.sum(-1).clamp(min=1)  # [B, K]
    return per_mode.amin(dim=-1)  # [B]
