"""Models by name: ``create_model(name, **config)``."""

from __future__ import annotations

import functools
import inspect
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


def model_options(name: str) -> set[str]:
    """The keyword arguments the model registered as ``name`` takes (its ``model.*`` config keys).

    A subclass that forwards ``**config`` to its parent is followed up the class hierarchy.
    """
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; registered: {sorted(MODELS)}")
    builder = MODELS[name]
    fixed: set[str] = set()
    if isinstance(builder, functools.partial):
        fixed = set(builder.keywords)
        builder = builder.func
    targets = [klass.__init__ for klass in builder.__mro__ if "__init__" in vars(klass)] if isinstance(builder, type) else [builder]
    options: set[str] = set()
    for target in targets:
        parameters = inspect.signature(target).parameters
        options |= {key for key, p in parameters.items() if key != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
        if not any(p.kind == p.VAR_KEYWORD for p in parameters.values()):
            break
    # a subclass may fix some of its parent's arguments (AutoBotJoint / AutoBotEgo fix ``joint``)
    return options - fixed - set(getattr(builder, "fixed_options", ()))


def is_joint(name: str) -> bool:
    """Whether the model registered as ``name`` predicts with scene-level (joint) modes; the others
    are scored on the focal agent (``rmp.training.modules.scored_agents``)."""
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; registered: {sorted(MODELS)}")
    builder = MODELS[name]
    return bool(getattr(builder.func if isinstance(builder, functools.partial) else builder, "joint", False))


def list_models() -> list[str]:
    return sorted(MODELS)


register_model("autobot_joint", AutoBotJoint)
register_model("autobot_ego", AutoBotEgo)

from rmp.models.hivt import HiVT64, HiVT128  # noqa: E402  (kept beside its entries)

register_model("hivt64", HiVT64)
register_model("hivt128", HiVT128)
