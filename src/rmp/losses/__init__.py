"""Training losses, one module per family, and the registry that pairs a backbone with its loss.

``create_loss(name, **config)`` builds a registered loss; every loss takes the common model output
contract (see ``rmp.models``) and returns a dict with at least ``total``.
"""

from __future__ import annotations

import importlib
from typing import Any

from torch import nn

from rmp.losses.autobot import AutoBotLoss, bivariate_gaussian_entropy, bivariate_gaussian_nll

# name -> "module:Class", imported on first use so a backbone's loss module loads only when chosen
LOSSES: dict[str, str] = {
    "autobot": "rmp.losses.autobot:AutoBotLoss",
    "hivt": "rmp.losses.laplace:HiVTLoss",
}


def create_loss(name: str, **config: Any) -> nn.Module:
    """Build the loss registered as ``name`` with ``config`` as keyword arguments."""
    if name not in LOSSES:
        raise KeyError(f"unknown loss {name!r}; registered: {sorted(LOSSES)}")
    module, _, attribute = LOSSES[name].partition(":")
    return getattr(importlib.import_module(module), attribute)(**config)


__all__ = ["AutoBotLoss", "LOSSES", "bivariate_gaussian_entropy", "bivariate_gaussian_nll", "create_loss"]
