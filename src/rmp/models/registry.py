"""Models by name: ``create_model(name, **config)``."""

from __future__ import annotations

from typing import Callable

from torch import nn

from rmp.models.autobot import AutoBotEgo, AutoBotJoint

MODELS: dict[str, Callable[..., nn.Module]] = {}


def register_model(name: str, builder: Callable[..., nn.Module]) -> None:
    """Make ``builder(**config)`` available as ``create_model(name, **config)``."""
    if name in MODELS:
        raise ValueError(f"model {name!r} is already registered")
    MODELS[name] = builder


def create_model(name: str, **config) -> nn.Module:
    """Build a registered model; ``config`` goes to its constructor."""
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; registered: {sorted(MODELS)}")
    return MODELS[name](**config)


def list_models() -> list[str]:
    return sorted(MODELS)


register_model("autobot_joint", AutoBotJoint)
register_model("autobot_ego", AutoBotEgo)

from rmp.models.hivt import HiVT64, HiVT128  # noqa: E402  (kept beside its entries)

register_model("hivt64", HiVT64)
register_model("hivt128", HiVT128)
