"""Multi-layer perceptrons."""

from __future__ import annotations

import torch
from torch import nn

from rmp.models.layers.dropout import Dropout


class MLP(nn.Sequential):
    """``Linear -> [LayerNorm] -> ReLU -> [Dropout]`` repeated, then a last ``Linear``.

    ``hidden_dims`` lists the widths between ``in_dim`` and ``out_dim`` (empty: one ``Linear``).
    Works on any leading shape: ``[..., in_dim] -> [..., out_dim]``.
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dims: tuple[int, ...] | list[int],
        out_dim: int,
        norm: bool = False,
        dropout: float = 0.0,
    ):
        layers: list[nn.Module] = []
        width = in_dim
        for hidden in hidden_dims:
            layers.append(nn.Linear(width, hidden))
            if norm:
                layers.append(nn.LayerNorm(hidden))
            layers.append(nn.ReLU(inplace=True))
            if dropout > 0:
                layers.append(Dropout(dropout))
            width = hidden
        layers.append(nn.Linear(width, out_dim))
        super().__init__(*layers)


class FeedForward(nn.Module):
    """The transformer's position-wise feed-forward net: ``Linear(D, F) -> ReLU -> [Dropout] -> Linear(F, D)``.

    The inner dropout is off by default: on the F-wide activations it is the costliest dropout of a
    block on CPU, and the blocks already drop the residual branch.
    """

    def __init__(self, dim: int, hidden_dim: int, dropout: float = 0.0):
        super().__init__()
        self.linear1 = nn.Linear(dim, hidden_dim)
        self.linear2 = nn.Linear(hidden_dim, dim)
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(self.dropout(torch.relu(self.linear1(x))))  # [..., D]
