"""Small reusable blocks: MLPs, attention, transformer layers, positional encoding."""

from rmp.models.layers.attention import CrossAttention, SelfAttention, attend, self_attention_mask
from rmp.models.layers.dropout import Dropout
from rmp.models.layers.mlp import MLP, FeedForward
from rmp.models.layers.positional import SinusoidalEncoding
from rmp.models.layers.transformer import (
    CrossAttentionLayer,
    FeedForwardLayer,
    SelfAttentionBlock,
    SelfAttentionLayer,
)

__all__ = [
    "MLP",
    "CrossAttention",
    "CrossAttentionLayer",
    "Dropout",
    "FeedForward",
    "FeedForwardLayer",
    "SelfAttention",
    "SelfAttentionBlock",
    "SelfAttentionLayer",
    "SinusoidalEncoding",
    "attend",
    "self_attention_mask",
]
