"""``HiVTLoss``: the HiVT objective for per-agent mixtures of per-step Laplace distributions.

For each agent with a target cell (``target_mask``), K modes of locations ``loc`` and scales ``scale``
(Laplace b, one per axis) and per-agent mode logits:

* the best mode k* is the one of least summed displacement ``sum_c ||loc_k,c - target_c||`` over the
  agent's target cells (winner takes all);
* ``reg``  the Laplace NLL of k* on the target cells, ``log(2 b) + |target - loc| / b`` per axis;
* ``cls``  the cross-entropy of the mode logits against the soft target ``softmax_k(-ADE_k)``, the
  mean displacement of each mode over the agent's target cells, detached (HiVT's soft targets);
* ``total = reg_weight * reg + cls_weight * cls``; ``ade``, the best mode's ADE, is logged (no gradient).

Axes: if the prediction carries ``anchor_heading`` [B, N] (HiVT does), ``scale`` is along each agent's
own axes and the residual ``target - loc`` is rotated into them first; otherwise along the scene axes.

``reduction="mean"``: ``reg`` averages over target cells and both axes (as HiVT does), ``cls`` and
``ade`` over agents with a target; ``"sum"``: sums over the same; ``"none"``: per agent [B, N] (zero
for agents without target cells; ``reg`` the mean over that agent's cells and axes).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

Reduction = Literal["mean", "sum", "none"]


def laplace_nll(residual: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """-log Laplace(x | mu, b) per coordinate from the residual ``x - mu``: ``log(2 b) + |x - mu| / b`` (nats)."""
    return torch.log(2.0 * scale) + residual.abs() / scale


class HiVTLoss(nn.Module):
    """Laplace NLL of the best mode per agent + soft-target cross-entropy on the modes (module docstring).

    ``forward(prediction, target [B, N, T', 2], target_mask [B, N, T'])`` with ``prediction`` holding
    ``loc`` / ``scale`` [B, K, N, T', 2] (scene-frame metres) and ``mode_logits`` [B, N, K]; returns
    a dict of ``total``, ``reg``, ``cls`` and ``ade``, reduced by ``reduction``.
    """

    def __init__(self, reg_weight: float = 1.0, cls_weight: float = 1.0, reduction: Reduction = "mean", eps: float = 1e-6):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self.reg_weight = reg_weight
        self.cls_weight = cls_weight
        self.reduction: Reduction = reduction
        self.eps = eps

    def forward(
        self, prediction: dict[str, torch.Tensor], target: torch.Tensor, target_mask: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        loc = prediction["loc"].float()  # [B, K, N, T, 2]
        scale = prediction["scale"].float().clamp(min=self.eps)
        logits = prediction["mode_logits"].float()  # [B, N, K]
        batch, modes, agents, steps, _ = loc.shape
        if target.shape[:3] != (batch, agents, steps) or target_mask.shape != (batch, agents, steps):
            raise ValueError(
                f"target {tuple(target.shape)} / target_mask {tuple(target_mask.shape)} do not match the prediction's "
                f"[B, N, T'] = {(batch, agents, steps)}"
            )
        if logits.shape != (batch, agents, modes):
            raise ValueError(f"mode_logits has shape {tuple(logits.shape)}, expected per-agent [B, N, K] = {(batch, agents, modes)}")
        mask = target_mask.bool()
        # cells outside the target get the location as target: finite, then zeroed by the mask
        target = torch.where(mask[:, None, ..., None], target[:, None, ..., :2].float(), loc.detach())  # [B, K, N, T, 2]
        cells = mask.to(loc.dtype)  # [B, N, T]
        counts = cells.sum(-1)  # [B, N]
        has_target = counts > 0  # [B, N]

        residual = target - loc  # [B, K, N, T, 2]
        distance = torch.linalg.vector_norm(residual, dim=-1)  # [B, K, N, T]
        displacement = (distance * cells[:, None]).sum(-1)  # [B, K, N]
        best = displacement.detach().argmin(dim=1)  # [B, N]

        if "anchor_heading" in prediction:  # scales are along each agent's axes
            heading = prediction["anchor_heading"].float()[:, None, :, None]  # [B, 1, N, 1]
            cos, sin = torch.cos(heading), torch.sin(heading)
            x, y = residual[..., 0], residual[..., 1]
            residual = torch.stack([cos * x + sin * y, cos * y - sin * x], dim=-1)
        nll = laplace_nll(residual, scale).sum(-1)  # [B, K, N, T]
        index = best[:, None, :, None].expand(-1, 1, -1, steps)  # [B, 1, N, T]
        best_nll = (nll.gather(1, index).squeeze(1) * cells).sum(-1)  # [B, N], summed over cells and axes
        best_ade = distance.detach().gather(1, index).squeeze(1).mul(cells).sum(-1) / counts.clamp(min=1)  # [B, N]

        ade_per_mode = displacement.detach() / counts.clamp(min=1)[:, None]  # [B, K, N]
        soft_target = F.softmax(-ade_per_mode, dim=1).transpose(1, 2)  # [B, N, K]
        cross_entropy = -(soft_target * F.log_softmax(logits, dim=-1)).sum(-1)  # [B, N]

        zero = loc.new_zeros(())
        cross_entropy = torch.where(has_target, cross_entropy, zero)
        best_ade = torch.where(has_target, best_ade, zero)
        if self.reduction == "none":
            terms = {"reg": best_nll / (2.0 * counts.clamp(min=1)), "cls": cross_entropy, "ade": best_ade}
        elif self.reduction == "sum":
            terms = {"reg": best_nll.sum(), "cls": cross_entropy.sum(), "ade": best_ade.sum()}
        else:
            agents_with_target = has_target.sum().clamp(min=1)
            terms = {
                "reg": best_nll.sum() / (2.0 * counts.sum()).clamp(min=1),
                "cls": cross_entropy.sum() / agents_with_target,
                "ade": best_ade.sum() / agents_with_target,
            }
        terms["total"] = self.reg_weight * terms["reg"] + self.cls_weight * terms["cls"]
        terms["ade"] = terms["ade"].detach()
        return terms
