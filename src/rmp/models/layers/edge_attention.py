"""Attention over edge lists: each receiver attends to its own incoming edges (message passing).

The dense masks of a batch (which agent sees which neighbour at which step, which map segment lies
near which agent) are turned into edge lists with ``nonzero`` and the softmax runs per receiver with
``index_add``: memory and compute grow with the edges that exist, not with every pair of the padded
batch. Pure PyTorch, no graph library.
"""

from __future__ import annotations

import torch
from torch import nn

from rmp.models.layers.dropout import Dropout


def edge_softmax(scores: torch.Tensor, receiver: torch.Tensor, num_receivers: int) -> torch.Tensor:
    """Softmax of ``scores`` [E, H] over the edges of each receiver (``receiver`` [E] int64 in
    ``[0, num_receivers)``); returns float32 weights [E, H]. Receivers without edges get none."""
    scores = scores.float()
    heads = scores.shape[1]
    index = receiver[:, None].expand(-1, heads)  # [E, H]
    # the shift only keeps exp() in range; it carries no gradient
    maximum = scores.new_full((num_receivers, heads), float("-inf"))
    maximum = maximum.scatter_reduce(0, index, scores.detach(), "amax", include_self=True)  # [R, H]
    weights = torch.exp(scores - maximum[receiver])  # [E, H], 1 at each receiver's maximum
    total = scores.new_zeros(num_receivers, heads).index_add(0, receiver, weights)  # [R, H], >= 1 where used
    return weights / total[receiver]


class EdgeAttentionBlock(nn.Module):
    """A pre-norm block: gated multi-head attention of receivers over their edges, then an FFN.

    ``forward(x [R, D], receiver [E], memory [E, D] | None, sender [E] | None, edge [E, D] | None)``
    returns the updated receivers [R, D]. Keys and values come from ``memory`` (one embedding per
    edge, e.g. a neighbour seen from the receiver's frame) or, when it is None, from the normalised
    ``x`` of the ``sender`` rows, plus a projection of ``edge`` when the block has ``edge_features``.

    The attended message ``m`` is blended with the receiver itself through a learned gate, ``u = m +
    g * (W_self h - m)`` with ``g = sigmoid(W_m m + W_h h)`` (the update of HiVT's layers), so a
    receiver with no edge (``m = 0``) keeps a finite, gated copy of itself.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.1, edge_features: bool = False):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.edge_key = nn.Linear(dim, dim) if edge_features else None
        self.edge_value = nn.Linear(dim, dim) if edge_features else None
        self.self_projection = nn.Linear(dim, dim)
        self.gate_message = nn.Linear(dim, dim)
        self.gate_receiver = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.attention_dropout = Dropout(dropout)
        self.dropout = Dropout(dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.feed_forward = nn.Sequential(
            nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), Dropout(dropout), nn.Linear(4 * dim, dim)
        )

    def forward(
        self,
        x: torch.Tensor,
        receiver: torch.Tensor,
        memory: torch.Tensor | None = None,
        sender: torch.Tensor | None = None,
        edge: torch.Tensor | None = None,
    ) -> torch.Tensor:
        receivers, dim = x.shape
        heads = self.num_heads
        head_dim = dim // heads
        h = self.norm1(x)  # [R, D]
        if memory is None:
            if sender is None:
                raise ValueError("EdgeAttentionBlock needs memory or sender")
            memory = h[sender]  # [E, D]
        key, value = self.key(memory), self.value(memory)  # [E, D]
        if edge is not None:
            if self.edge_key is None or self.edge_value is None:
                raise ValueError("this block was built without edge_features")
            key = key + self.edge_key(edge)
            value = value + self.edge_value(edge)
        edges = key.shape[0]
        query = self.query(h)[receiver].view(edges, heads, head_dim)  # [E, H, Dh]
        scores = (query * key.view(edges, heads, head_dim)).sum(-1) * head_dim**-0.5  # [E, H]
        weights = self.attention_dropout(edge_softmax(scores, receiver, receivers)).to(value.dtype)  # [E, H]
        weighted = weights[..., None] * value.view(edges, heads, head_dim)  # [E, H, Dh]
        message = weighted.new_zeros(receivers, heads, head_dim).index_add(0, receiver, weighted).view(receivers, dim)
        gate = torch.sigmoid(self.gate_message(message) + self.gate_receiver(h))  # [R, D]
        update = message + gate * (self.self_projection(h) - message)
        x = x + self.dropout(self.out(update))
        return x + self.dropout(self.feed_forward(self.norm2(x)))  # [R, D]
