from __future__ import annotations

import pytest

from rmp.data.cache import write_cache
from rmp.data.synthetic import convert_synthetic


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    """train / val / test caches of synthetic scenarios (20 + 30 steps at 10 Hz)."""
    root = tmp_path_factory.mktemp("synthetic")
    for split, start, count in (("train", 0, 96), ("val", 1000, 32), ("test", 2000, 32)):
        write_cache(
            root / split, list(range(start, start + count)), convert_synthetic, source="synthetic", split=split,
            time_step=0.1, history_steps=20, future_steps=30, items_per_shard=40, progress=False,
        )
    return root
