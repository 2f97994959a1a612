"""Sinusoidal position (time-step) encoding."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEncoding(nn.Module):
    """The fixed encoding of Vaswani et al. (2017) for integer positions ``0 .. max_length - 1``.

    ``forward(length)`` returns ``[length, dim]``; it has no parameters (a buffer, not saved).
    """

    def __init__(self, dim: int, max_length: int = 256):
        super().__init__()
        if dim % 2:
            raise ValueError(f"dim must be even, got {dim}")
        position = torch.arange(max_length, dtype=torch.float32)[:, None]  # [L, 1]
        frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))  # [D/2]
        table = torch.zeros(max_length, dim)
        table[:, 0::2] = torch.sin(position * frequency)
        table[:, 1::2] = torch.cos(position * frequency)
        self.register_buffer("table", table, persistent=False)  # [L, D]
        self.max_length = max_length

    def forward(self, length: int) -> torch.Tensor:
        if length > self.max_length:
            raise ValueError(f"sequence of {length} steps is longer than max_length={self.max_length}")
        return self.table[:length]  # [length, D]
