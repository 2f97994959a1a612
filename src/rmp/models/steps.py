"""The decoded-steps argument every backbone takes: ``model(batch, steps=...)``."""

from __future__ import annotations

import torch


def check_steps(steps: torch.Tensor | None, num_steps: int, device: torch.device) -> torch.Tensor:
    """The step indices to decode as int64 [T'] on ``device``; None gives 0 .. T - 1."""
    if steps is None:
        return torch.arange(num_steps, device=device)
    steps = torch.as_tensor(steps, device=device)
    if steps.ndim != 1 or steps.numel() == 0 or steps.is_floating_point() or steps.dtype == torch.bool:
        raise ValueError(f"steps must be a non-empty 1-D integer tensor of step indices, got {steps.dtype} {tuple(steps.shape)}")
    if torch.compiler.is_exporting():  # the exported graph takes the steps it was traced with
        return steps.long()
    if int(steps.min()) < 0 or int(steps.max()) >= num_steps:
        raise ValueError(f"steps must lie in [0, {num_steps}), got {steps.min().item()}..{steps.max().item()}")
    return steps.long()
