"""Multi-head attention on ``torch.nn.functional.scaled_dot_product_attention``.

Masks are boolean and mean "may attend" (True) - the SDPA convention, the opposite of
``nn.MultiheadAttention``'s ``key_padding_mask``. A query row with no allowed key would give NaN, so
both modules make that impossible: self-attention always lets a query see itself, cross-attention
adds a learned *null* key/value that every query may attend to ("nothing relevant here").

Dropout is applied by the blocks to the attention *output*, not to the attention weights: the CPU
flash kernel has no dropout and falling back to the math kernel costs about 4x.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def attend(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, num_heads: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Scaled dot-product attention over ``num_heads`` heads.

    ``query`` [B, L, D], ``key`` / ``value`` [B, S, D], ``mask`` [B, L, S] or [B, 1, S] bool (True =
    may attend) or None. Returns [B, L, D].
    """
    batch, length, dim = query.shape
    head_dim = dim // num_heads
    q = query.view(batch, length, num_heads, head_dim).transpose(1, 2)  # [B, H, L, Dh]
    k = key.view(batch, key.shape[1], num_heads, head_dim).transpose(1, 2)  # [B, H, S, Dh]
    v = value.view(batch, value.shape[1], num_heads, head_dim).transpose(1, 2)  # [B, H, S, Dh]
    if mask is not None:
        mask = mask.unsqueeze(1)  # [B, 1, L|1, S], broadcast over heads
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [B, H, L, Dh]
    return out.transpose(1, 2).reshape(batch, length, dim)  # [B, L, D]


def self_attention_mask(key_mask: torch.Tensor) -> torch.Tensor:
    """[B, L] keys that may be attended -> [B, L, L] mask that also always allows the query itself."""
    length = key_mask.shape[-1]
    eye = torch.eye(length, dtype=torch.bool, device=key_mask.device)  # [L, L]
    return key_mask[:, None, :] | eye  # [B, L, L]


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused QKV projection.

    ``forward(x [B, L, D], key_mask [B, L] | None) -> [B, L, D]``; a query always sees itself, so rows
    whose keys are all masked stay finite.

    Short sequences (``L < pack_length``, e.g. attention across 8 agents) are packed: ``G`` of them are
    laid side by side in one sequence with a block-diagonal mask. The result is identical; the CPU
    kernel runs ``G`` times fewer tiny problems, which is several times faster. ``pack_length=0``
    turns packing off.
    """

    def __init__(self, dim: int, num_heads: int, pack_length: int = 32):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.pack_length = pack_length
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        batch, length, dim = x.shape
        group = self.pack_length // length if self.pack_length else 1
        group = max(1, min(group, batch))
        if group > 1:
            return self._packed(x, key_mask, group)
        mask = None if key_mask is None else self_attention_mask(key_mask)  # [B, L, L]
        q, k, v = self.qkv(x).chunk(3, dim=-1)  # 3 x [B, L, D]
        return self.out(attend(q, k, v, self.num_heads, mask))  # [B, L, D]

    def _packed(self, x: torch.Tensor, key_mask: torch.Tensor | None, group: int) -> torch.Tensor:
        batch, length, dim = x.shape
        padded = -batch % group
        if padded:
            x = F.pad(x, (0, 0, 0, 0, 0, padded))  # [B + pad, L, D]
            if key_mask is not None:
                key_mask = F.pad(key_mask, (0, 0, 0, padded))
        packs = x.shape[0] // group
        x = x.reshape(packs, group * length, dim)  # [B / G, G * L, D]
        block = torch.arange(group * length, device=x.device) // length  # [G * L], the sequence of each slot
        mask = block[:, None] == block[None, :]  # [G * L, G * L], block-diagonal (includes the diagonal)
        if key_mask is None:
            mask = mask[None]  # [1, G * L, G * L]
        else:
            eye = torch.eye(group * length, dtype=torch.bool, device=x.device)
            mask = (mask & key_mask.reshape(packs, 1, group * length)) | eye  # [B / G, G * L, G * L]
        q, k, v = self.qkv(x).chunk(3, dim=-1)  # 3 x [B / G, G * L, D]
        out = self.out(attend(q, k, v, self.num_heads, mask))  # [B / G, G * L, D]
        return out.reshape(packs * group, length, dim)[:batch]  # [B, L, D]


class CrossAttention(nn.Module):
    """Multi-head attention from queries to a memory, with an optional learned null key/value.

    ``forward(x [B, L, D], memory [B, S, D], memory_mask [B, S] | None) -> [B, L, D]``. With
    ``null_token`` every query may attend to the null slot, so a memory with no valid entry (an agent
    never shown, a scene without map) gives a finite, learned answer.
    """

    def __init__(self, dim: int, num_heads: int, null_token: bool = True):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.query = nn.Linear(dim, dim)
        self.key_value = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.null = nn.Parameter(torch.randn(dim) * 0.02) if null_token else None

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        batch = x.shape[0]
        key_value = self.key_value(memory)  # [B, S, 2D]
        if self.null is not None:
            null = F.linear(self.null, self.key_value.weight, self.key_value.bias).expand(batch, 1, -1)  # [B, 1, 2D]
            key_value = torch.cat([null, key_value], dim=1)  # [B, 1 + S, 2D]
            if memory_mask is not None:
                memory_mask = F.pad(memory_mask, (1, 0), value=True)  # [B, 1 + S]
        key, value = key_value.chunk(2, dim=-1)  # 2 x [B, S', D]
        mask = None if memory_mask is None else memory_mask[:, None, :]  # [B, 1, S']
        return self.out(attend(self.query(x), key, value, self.num_heads, mask))  # [B, L, D]
