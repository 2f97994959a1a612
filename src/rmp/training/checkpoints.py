"""The one checkpoint loader, and the transfer of pretrained weights by parameter-name prefix.

Checkpoints are read with ``torch.load(weights_only=True)``: tensors and plain containers only,
no code is unpickled. The stage, config and horizons come from the checkpoint's hyperparameters.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn

from rmp.training.modules import STAGES


class CheckpointError(RuntimeError):
    pass


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # a corrupt file or one holding pickled code
        raise CheckpointError(f"{path}: not a loadable rmp checkpoint ({type(error).__name__}: {error})") from error
    if "state_dict" not in payload or "hyper_parameters" not in payload or "config" not in payload["hyper_parameters"]:
        raise CheckpointError(f"{path}: no rmp state_dict / hyper_parameters in this checkpoint")
    return payload


def load_module(path: str | os.PathLike, config_overrides: dict[str, Any] | None = None):
    """Rebuild the LightningModule of a checkpoint (optionally with changed config groups)."""
    payload = read_checkpoint(path)
    hyper = dict(payload["hyper_parameters"])
    config = _merge(hyper["config"], config_overrides or {})
    stage = config["stage"]
    module = STAGES[stage](config, hyper["time_step"], hyper["history_steps"], hyper["future_steps"])
    missing, unexpected = module.load_state_dict(payload["state_dict"], strict=False)
    # metric states are not persistent; anything else missing is an error
    missing = [k for k in missing if "metrics" not in k]
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit the model (missing {missing[:5]}, unexpected {unexpected[:5]})")
    return module


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def transfer_pretrained(
    network: nn.Module,
    pretrained: str | os.PathLike,
    prefixes: tuple[str, ...],
    init_decoder: bool = False,
) -> list[str]:
    """Copy the pretrained encoder (parameters under ``prefixes``) into ``network``.

    With ``init_decoder`` every parameter of matching name and shape is copied (the authors' code
    starts fine-tuning from the whole pretrained model); otherwise the task decoder stays fresh.
    Returns the names copied.
    """
    state = read_checkpoint(pretrained)["state_dict"]
    source = {k[len("network.") :]: v for k, v in state.items() if k.startswith("network.")}
    target = network.state_dict()
    copied: list[str] = []
    for name, value in target.items():
        wanted = init_decoder or name.startswith(prefixes)
        if not wanted:
            continue
        if name not in source:
            if name.startswith(prefixes):
                raise CheckpointError(f"{pretrained}: has no '{name}' for the encoder; is it a pretraining run of the same model?")
            continue
        if source[name].shape != value.shape:
            raise CheckpointError(f"{pretrained}: '{name}' has shape {tuple(source[name].shape)}, the model needs {tuple(value.shape)}")
        target[name] = source[name].clone()
        copied.append(name)
    network.load_state_dict(target)
    return copied


def freeze(network: nn.Module, prefixes: tuple[str, ...]) -> int:
    """Stop gradients into the parameters under ``prefixes``; returns how many were frozen."""
    count = 0
    for name, param in network.named_parameters():
        if name.startswith(prefixes):
            param.requires_grad_(False)
            count += param.numel()
    return count
