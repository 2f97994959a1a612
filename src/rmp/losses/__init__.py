"""Training losses, one module per family, and the registry that pairs a backbone with its loss.

``create_loss(name, **config)`` builds a registered loss; every loss takes the common model output
contract (see ``rmp.models``) and returns a dict with at least ``total``.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from torch import nn

from rmp.losses.autobot import AutoBotLoss, bivariate_gaussian_entropy, bivariate_gaussian_nll

# name -> "module:Class", imported on first use so a backbone's loss module loads only when chosen
LOSSES: dict[str, str] = {
    "autobot": "rmp.losses.autobot:AutoBotLoss",
    "hivt": "rmp.losses.laplace:HiVTLoss",
}


def loss_class(name: str) -> type:
    """The class registered as ``name``."""
    if name not in LOSSES:
        raise KeyError(f"unknown loss {name!r}; registered: {sorted(LOSSES)}")
    module, _, attribute = LOSSES[name].partition(":")
    return getattr(importlib.import_module(module), attribute)


def loss_options(name: str) -> set[str]:
    """The keyword arguments the loss registered as ``name`` takes (its config keys)."""
    return {key for key in inspect.signature(loss_class(name).__init__).parameters if key != "self"}


def create_loss(name: str, **config: Any) -> nn.Module:
    """Build the loss registered as ``name`` with ``config`` as keyword arguments."""
    return loss_class(name)(**config)


__all__ = ["AutoBotLoss", "LOSSES", "loss_class", "loss_options", "bivariate_gaussian_entropy", "bivariate_gaussian_nll", "create_loss"]
