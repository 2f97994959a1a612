"""Sinusoidal position (time-step) encoding."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEncoding(nn.Module):
    """The fixed encoding of Vaswani et al. (2017) for integer positions ``0 .. max_length - 1``.

    ``forward(length)`` returns the rows of positions ``0 .. length - 1``, ``[length, dim]``;
    ``forward(positions)`` with an integer tensor ``[L]`` returns the rows of those positions,
    ``[L, dim]`` (e.g. the real step indices of a subset of time steps). No parameters (a buffer,
    not saved).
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

    def forward(self, positions: int | torch.Tensor) -> torch.Tensor:
        if isinstance(positions, int):
            if positions > self.max_length:
                raise ValueError(f"sequence of {positions} steps is longer than max_length={self.max_length}")
            return self.table[:positions]  # [length, D]
        if not torch.compiler.is_exporting() and positions.numel() and (int(positions.min()) < 0 or int(positions.max()) >= self.max_length):
            raise ValueError(f"positions must lie in [0, {self.max_length}), got {positions.min()}..{positions.max()}")
        return self.table[positions]  # [L, D]
