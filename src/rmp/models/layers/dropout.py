"""Dropout whose mask comes from 16-bit random integers: the same function as ``nn.Dropout``, faster on CPU.

``torch.nn.functional.dropout`` draws a float Bernoulli per element; on this CPU that was 10 % of an
AutoBot-Joint training step (``bernoulli_``). Drawing int16 integers uniform on [0, 2**15) and
keeping those at or above ``round(p * 2**15)`` costs about a third as much, forward and backward
together half (13 ms against 25 ms for a [23040, 128] activation, 2 threads). The drop
probability is ``p`` rounded to a multiple of 2**-15 (exact for 0, 0.1 to 3e-5), and the kept
values are scaled by the inverse of the *rounded* keep probability, so the expectation is exact.
"""

from __future__ import annotations

import torch
from torch import nn

_LEVELS = 2**15  # int16 ``random_()`` draws uniformly from [0, 2**15)


def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """``x`` with each element zeroed with probability ``p`` (to 2**-15) and the rest scaled to keep the mean."""
    if not training or p <= 0.0:
        return x
    if p >= 1.0:
        return x * 0.0
    threshold = round(p * _LEVELS)
    if threshold == 0:
        return x
    keep = torch.empty(x.shape, dtype=torch.int16, device=x.device).random_() >= threshold  # [...]
    scale = _LEVELS / (_LEVELS - threshold)
    return x * keep.to(x.dtype).mul_(scale)


class Dropout(nn.Module):
    """Drop-in for ``nn.Dropout(p)`` (no parameters, same state dict) using ``dropout`` above."""

    def __init__(self, p: float = 0.5):
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
