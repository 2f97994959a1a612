"""Post-norm transformer blocks: the Multi-head Attention Block (MAB) of Set Transformers.

``MAB(X, Y) = LayerNorm(H + FFN(H))`` with ``H = LayerNorm(X + Attention(X, Y))``, the form the
AutoBots paper uses. Each sub-layer here is one residual step ``x = LayerNorm(x + Dropout(f(x)))``
so a block can chain several attentions (self, context, map) before its feed-forward step.
(Adding the residual in place was tried: no faster at inference, 10-15% slower in training.)
"""

from __future__ import annotations

import torch
from torch import nn

from rmp.models.layers.attention import CrossAttention, SelfAttention
from rmp.models.layers.dropout import Dropout
from rmp.models.layers.mlp import FeedForward


class SelfAttentionLayer(nn.Module):
    """``x = LN(x + Dropout(SelfAttention(x)))``; ``forward(x [B, L, D], key_mask [B, L] | None)``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0, pack_length: int = 32):
        super().__init__()
        self.attention = SelfAttention(dim, num_heads, pack_length)
        self.norm = nn.LayerNorm(dim)
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None, causal: bool = False) -> torch.Tensor:
        return self.norm(x + self.dropout(self.attention(x, key_mask, causal)))  # [B, L, D]


class CrossAttentionLayer(nn.Module):
    """``x = LN(x + Dropout(CrossAttention(x, memory)))``; ``forward(x [B, L, D], memory [B, S, D], memory_mask [B, S])``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0, null_token: bool = True):
        super().__init__()
        self.attention = CrossAttention(dim, num_heads, null_token)
        self.norm = nn.LayerNorm(dim)
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.norm(x + self.dropout(self.attention(x, memory, memory_mask)))  # [B, L, D]


class FeedForwardLayer(nn.Module):
    """``x = LN(x + Dropout(FFN(x)))``."""

    def __init__(self, dim: int, hidden_dim: int, dropout: float = 0.0):
        super().__init__()
        self.feed_forward = FeedForward(dim, hidden_dim)
        self.norm = nn.LayerNorm(dim)
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.dropout(self.feed_forward(x)))  # [..., D]


class SelfAttentionBlock(nn.Module):
    """A transformer encoder layer (self-attention then feed-forward), post-norm."""

    def __init__(self, dim: int, num_heads: int, hidden_dim: int, dropout: float = 0.0, pack_length: int = 32):
        super().__init__()
        self.attention = SelfAttentionLayer(dim, num_heads, dropout, pack_length)
        self.feed_forward = FeedForwardLayer(dim, hidden_dim, dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.feed_forward(self.attention(x, key_mask))  # [B, L, D]
