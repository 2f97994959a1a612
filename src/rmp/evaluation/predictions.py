"""A checkpoint's network run over a dataset for inference: the device, the threads, the precision.

``collect_predictions`` gives the tensors of the module's ``predict_step`` for every scenario (the
output contract ``scoring``, ``rmp predict``, the plots and the studies read);
``add_inference_arguments`` adds the flags ``rmp evaluate`` and ``rmp predict`` share.
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import nn

from rmp.data.cache import count_argument
from rmp.data.loader import ScenarioDataset, make_loader
from rmp.training.config import add_device_argument, native_bf16, quiet_lightning, resolve_device

PRECISIONS = ("fp32", "bf16")


def add_inference_arguments(parser: argparse.ArgumentParser) -> None:
    """``--threads``, ``--precision`` and ``--device``."""
    parser.add_argument("--threads", type=count_argument, default=None,
                        help="torch threads (default: 1 for batches of up to 4 scenes, which keeps latency steady when "
                             "other processes share the cores; every core for larger batches; rmp.threads)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="inference precision (default fp32); bf16: an AutoBot's weights and activations in bf16 "
                             "except the layers that read and write positions (faster on CPUs with bf16 matrix units; "
                             "positions within a few mm on average). Not the training key trainer.precision (Lightning's "
                             "32-true / bf16-mixed / auto), which is not read here")
    parser.add_argument("--compile", action="store_true",
                        help="run the network through torch.compile (inductor kernels, compiled on the first batch: about a "
                             "minute, again for a last batch of another size), checked against eager on that batch to 1e-4 m; "
                             "eager is the fallback, with a warning, where compiling fails or differs")
    add_device_argument(parser)


def set_threads(args: argparse.Namespace) -> int:
    """``--threads``, or the default for the command's ``--batch-size`` (``rmp.threads``), before
    anything is read. Returns the count set."""
    from rmp.threads import apply_inference_threads

    return apply_inference_threads(getattr(args, "threads", None), getattr(args, "batch_size", 64))


def set_inference_precision(module, precision: str, checkpoint: str | Path, device: torch.device | None = None) -> None:
    """``precision="bf16"``: cast an AutoBot module's body to bf16 (``rmp.models.autobot.body_to``) for
    inference on ``device`` (default: where its parameters are); its inputs and outputs stay fp32
    metres. ``"fp32"`` leaves it as it is."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return
    from rmp.models.autobot import AutoBot, body_to

    if not isinstance(module.network, AutoBot):
        raise ValueError(f"{checkpoint}: --precision {precision} is for AutoBot networks; "
                         f"{type(module.network).__name__} runs in fp32")
    kind = (device or next(module.network.parameters()).device).type
    if not native_bf16(kind):
        units = "native bf16 (compute capability 8.0 on)" if kind == "cuda" else "bf16 matrix units (AMX)"
        warnings.warn(f"--precision {precision}: this {kind.upper()} has no {units}, so PyTorch "
                      "emulates bf16 and inference is several times slower than fp32 (5x measured on an AVX2 CPU); "
                      "--precision fp32 is the fast choice here", stacklevel=2)
    body_to(module.network, torch.bfloat16)


COMPILE_TOLERANCE = 1e-4  # metres (positions) and logits


class CheckedCompile(nn.Module):
    """A network and its ``torch.compile``: the first call runs both, and the compiled one is used
    from then on only if its floating-point outputs equal eager's to ``COMPILE_TOLERANCE``; a failed
    compilation or a difference leaves eager for the rest of the run, with a warning (``reason``)."""

    def __init__(self, network: nn.Module, what: str = "the network"):
        super().__init__()
        self.network = network
        self.what = what
        self.compiled = None
        self.state = "unchecked"  # -> "compiled" | "eager"
        self.reason: str | None = None
        self.difference: float | None = None

    def _fall_back(self, reason: str) -> None:
        self.state, self.reason = "eager", reason
        warnings.warn(f"--compile: {self.what} runs eager: {reason}", stacklevel=3)

    def forward(self, *args, **kwargs):
        if self.state == "eager":
            return self.network(*args, **kwargs)
        if self.state == "compiled":
            try:
                return self.compiled(*args, **kwargs)
            except Exception as error:  # a recompilation (a new batch size) that fails
                self._fall_back(f"compiling failed ({type(error).__name__}: {str(error).strip()[:200]})")
                return self.network(*args, **kwargs)
        expected = self.network(*args, **kwargs)
        try:
            self.compiled = torch.compile(self.network, dynamic=False)
            got = self.compiled(*args, **kwargs)
        except Exception as error:  # no C++ compiler, an operator inductor does not take...
            self._fall_back(f"compiling failed ({type(error).__name__}: {(str(error).strip().splitlines() or [''])[0][:200]})")
            return expected
        self.difference = _max_difference(got, expected)
        if not self.difference <= COMPILE_TOLERANCE:  # NaN included
            self._fall_back(f"the compiled network differs from eager by {self.difference:.3g} (> {COMPILE_TOLERANCE:g})")
            return expected
        self.state = "compiled"
        return got


def _max_difference(got: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> float:
    """The largest absolute difference between two output dicts' floating-point tensors (NaN if any is not finite)."""
    worst = 0.0
    for key, want in expected.items():
        if not torch.is_tensor(want) or not want.is_floating_point():
            continue
        if key not in got or got[key].shape != want.shape:
            return math.nan
        difference = float((got[key].float() - want.float()).abs().max()) if want.numel() else 0.0
        if not math.isfinite(difference):
            return math.nan
        worst = max(worst, difference)
    return worst


def compile_network(module, checkpoint: str | Path) -> CheckedCompile:
    """``--compile``: the module's network behind a ``CheckedCompile`` (for inference)."""
    module.network = CheckedCompile(module.network, what=f"{checkpoint}'s network")
    return module.network


def lightning_device(device: torch.device) -> dict[str, Any]:
    """A torch device as Lightning's ``accelerator`` and ``devices`` arguments."""
    if device.type == "cuda":
        return {"accelerator": "cuda", "devices": [device.index or 0]}
    return {"accelerator": device.type, "devices": 1}


def collect_predictions(module, dataset: ScenarioDataset, batch_size: int, workers: int = 0, precision: str = "32-true",
                        device: str | torch.device = "auto"):
    """Run the module over a dataset on ``device`` (``resolve_device``: auto, cpu, cuda, cuda:N);
    returns the concatenated tensors of its predict_step, on the CPU (the module goes back there too)."""
    quiet_lightning()
    device = device if isinstance(device, torch.device) else resolve_device(device)
    trainer = L.Trainer(**lightning_device(device), precision=precision, logger=False, enable_checkpointing=False,
                        enable_progress_bar=True, enable_model_summary=False)
    loader = make_loader(dataset, batch_size, shuffle=False, workers=workers)
    parts = trainer.predict(module, dataloaders=loader)
    return {key: torch.cat([p[key].cpu() for p in parts]) for key in parts[0]}
