"""Layers: the two attention kernels agree, positions index the sinusoidal table."""

from __future__ import annotations

import pytest
import torch

from rmp.models.layers import SinusoidalEncoding, attend
from rmp.models.layers import attention


@pytest.mark.parametrize(
    "queries,keys,mask_kind",
    [(30, 30, None), (30, 30, "keys"), (40, 9, "keys"), (40, 9, None), (12, 12, "full"), (7, 80, "keys")],
)
def test_matmul_attention_matches_flash(queries: int, keys: int, mask_kind: str | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without autograd ``attend`` takes the matmul path (here for every mask kind); with it, the flash kernel: same numbers."""
    monkeypatch.setattr(attention, "MATMUL_QUERY_MASKS", True)
    torch.manual_seed(0)
    query, key, value = torch.randn(3, queries, 32), torch.randn(3, keys, 32), torch.randn(3, keys, 32)
    mask = None
    if mask_kind == "keys":
        mask = torch.rand(3, 1, keys) > 0.5
        mask[:, :, 0] = True  # a key for every query, as the null token guarantees
    elif mask_kind == "full":
        mask = (torch.rand(3, queries, keys) > 0.5) | torch.eye(queries, dtype=torch.bool)
    with torch.no_grad():
        fast = attend(query, key, value, 4, mask)
    flash = attend(query.requires_grad_(), key, value, 4, mask)  # autograd on: the flash kernel
    torch.testing.assert_close(fast, flash.detach(), rtol=1e-5, atol=1e-5)


def test_matmul_path_is_taken_only_without_autograd() -> None:
    query = torch.randn(2, 5, 8)
    assert attention._use_matmul(query, query, query, None)
    assert not attention._use_matmul(query.requires_grad_(), query, query, None)
    with torch.no_grad():
        assert attention._use_matmul(query, query, query, None)
        long_memory = torch.randn(2, attention.MATMUL_MAX_KEYS + 1, 8)
        assert not attention._use_matmul(query, long_memory, long_memory, None)
        assert not attention._use_matmul(query, query, query, torch.ones(2, 5, 5, dtype=torch.bool))  # per-query mask


def test_sinusoidal_positions_index_the_table() -> None:
    encoding = SinusoidalEncoding(16, max_length=40)
    torch.testing.assert_close(encoding(torch.arange(10)), encoding(10))
    steps = torch.tensor([20, 3, 39])
    torch.testing.assert_close(encoding(steps), encoding(40)[steps])
    with pytest.raises(ValueError, match="positions"):
        encoding(torch.tensor([40]))
    with pytest.raises(ValueError, match="max_length"):
        encoding(41)
