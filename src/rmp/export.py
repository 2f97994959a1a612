"""``rmp export CKPT OUT.pt2``: a fine-tuned AutoBot as a self-contained ``torch.export`` program.

The exported program is the network of a motion-prediction (or scratch) checkpoint as a function of
fixed-shape tensors, with its weights inside, loadable without this package's code
(``torch.export.load(OUT).module()``, or from C++ after AOTInductor compilation)::

    loc [B, K, N', Tf, 2], scale [B, K, N', Tf, 2], rho [B, K, N', Tf], mode_logits [B, K] | [B, N', K]
        = program(history_states [B, N, Th, 7], history_shown [B, N, Th] bool, agent_mask [B, N] bool,
                  agent_type [B, N] int64, map_points [B, S, P, 2], map_valid [B, S, P] bool, map_type [B, S] int64)

Inputs are what ``rmp.masking.Masker`` gives the network for the motion task, cut to the history:
states in the scene frame (the focal agent's last shown history cell at the origin, x along its
heading), zero where not shown, FEATURES order (``rmp.scenario``); row 0 is the focal agent.
Outputs are in the same frame (``rmp.scenario.to_source_frame`` with the scene's frame moves them
back). B, N, S and P are fixed at export (those of the data the check runs on: the checkpoint's
``data.max_agents`` / ``data.max_polylines``): pad with ``agent_mask`` / ``map_valid`` False.

The export is checked before it is written: on scenes of the data's split, the program's outputs
must equal the eager network's to ``TOLERANCE`` (metres for positions).

``--compile`` compiles the checked program ahead of time with AOTInductor (C++ kernels built by the
system's compiler, packaged with the weights into the same ``.pt2`` name): it is checked against the
eager network the same way, and where compiling fails (no C++ compiler, an operator the compiler
does not take) or its outputs differ, the plain program is written instead and the reason printed.
``load_program(path)`` reads either kind; without this package,
``torch._inductor.aoti_load_package(path)`` runs a compiled one, ``torch.export.load(path).module()``
a plain one.
"""

from __future__ import annotations

import argparse
import math
import os
import zipfile
from pathlib import Path
from typing import Callable

import torch
from torch import nn

INPUTS = ("history_states", "history_shown", "agent_mask", "agent_type", "map_points", "map_valid", "map_type")
OUTPUTS = ("loc", "scale", "rho", "mode_logits")
TOLERANCE = 1e-4


class ExportError(RuntimeError):
    """A checkpoint that cannot be exported, or an export that does not reproduce the network."""


class MotionPredictor(nn.Module):
    """The network of a task checkpoint with the motion-prediction contract above (history in, future out).

    The future cells are hidden for every agent, so only the ``history_steps`` columns are encoded
    (``AutoBot(..., encoded=...)``: the same numbers as the training-time model, which drops steps
    hidden everywhere) and the ``future_steps`` after them are decoded.
    """

    def __init__(self, network: nn.Module, history_steps: int, future_steps: int):
        super().__init__()
        self.network = network
        self.history_steps = history_steps
        self.future_steps = future_steps

    def forward(self, history_states, history_shown, agent_mask, agent_type, map_points, map_valid, map_type):
        batch, agents, history, features = history_states.shape
        future = history_states.new_zeros(batch, agents, self.future_steps, features)
        hidden = history_shown.new_zeros(batch, agents, self.future_steps)
        inputs = {
            "input_states": torch.cat([history_states, future], dim=2),  # [B, N, Th + Tf, F]
            "shown": torch.cat([history_shown, hidden], dim=2),
            "agent_mask": agent_mask,
            "agent_type": agent_type,
            "map_points": map_points,
            "map_valid": map_valid,
            "map_type": map_type,
        }
        steps = torch.arange(self.history_steps, self.history_steps + self.future_steps, device=history_states.device)
        encoded = torch.arange(self.history_steps, device=history_states.device)
        output = self.network(inputs, steps=steps, encoded=encoded)
        return tuple(output[key] for key in OUTPUTS)


def predictor_inputs(batch: dict[str, torch.Tensor], history_steps: int) -> tuple[torch.Tensor, ...]:
    """A masked motion-prediction batch (``Masker`` output) -> the predictor's input tuple."""
    return (
        batch["input_states"][:, :, :history_steps].contiguous(),
        batch["shown"][:, :, :history_steps].contiguous(),
        batch["agent_mask"],
        batch["agent_type"].long(),
        batch["map_points"],
        batch["map_valid"],
        batch["map_type"].long(),
    )


def load_predictor(checkpoint: str | os.PathLike) -> tuple[MotionPredictor, dict]:
    """The predictor of a task checkpoint and its module config; AutoBot backbones only."""
    from rmp.models.autobot import AutoBot
    from rmp.training.checkpoints import load_module

    module = load_module(checkpoint)
    if module.config["stage"] == "pretrain":
        raise ExportError(f"{checkpoint}: a pretraining checkpoint; export a fine-tuned or scratch one")
    if module.config["mask"]["task"] != "motion":
        raise ExportError(f"{checkpoint}: trained for task {module.config['mask']['task']!r}; the export contract is motion prediction")
    if not isinstance(module.network, AutoBot):
        raise ExportError(f"{checkpoint}: {type(module.network).__name__} cannot be exported yet (AutoBot-Joint / AutoBot-Ego only)")
    module.eval()
    return MotionPredictor(module.network, module.history_steps, module.future_steps).eval(), module


def check_batches(module, data: Path, split: str, count: int) -> list[tuple[torch.Tensor, ...]]:
    """``count`` single-scene input tuples from the data's split, masked as the module masks them."""
    from rmp.data.loader import ScenarioDataset

    if count < 1:
        raise ValueError(f"the export is checked on at least 1 scene, got check={count}")
    config = module.config
    dataset = ScenarioDataset(data / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    if len(dataset) == 0:
        raise ExportError(f"{dataset.cache.path}: no scenarios to check the export on")
    indices = torch.linspace(0, len(dataset) - 1, min(count, len(dataset))).long().tolist()
    with torch.no_grad():
        return [predictor_inputs(module._masked(dataset.__getitems__([i]), train=False), module.history_steps) for i in indices]


def max_difference(program: nn.Module, predictor: MotionPredictor, inputs: list[tuple[torch.Tensor, ...]]) -> float:
    """The largest absolute difference between the program's and the eager predictor's outputs;
    NaN when an output of either is not finite (``max(worst, nan)`` would drop the NaN)."""
    worst = 0.0
    with torch.no_grad():
        for example in inputs:
            for got, want in zip(program(*example), predictor(*example)):
                difference = float((got - want).abs().max())
                if not math.isfinite(difference):
                    return math.nan
                worst = max(worst, difference)
    return worst


def is_compiled_package(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an AOTInductor package (compiled kernels inside) rather than a plain
    ``torch.export`` program: both are zip archives, only a package holds ``data/aotinductor/``."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any("/data/aotinductor/" in f"/{name}" for name in archive.namelist())
    except zipfile.BadZipFile as error:
        raise ExportError(f"{path}: not an exported program (.pt2 is a zip archive): {error}") from error


def load_program(path: str | os.PathLike) -> Callable[..., tuple[torch.Tensor, ...]]:
    """An ``rmp export`` file as a callable with the contract above: the compiled package
    (``--compile``) or the plain program, whichever the file holds."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such exported program")
    if is_compiled_package(path):
        return torch._inductor.aoti_load_package(str(path))
    return torch.export.load(path).module()


def compile_program(program: torch.export.ExportedProgram, package: Path, predictor: MotionPredictor,
                    inputs: list[tuple[torch.Tensor, ...]]) -> tuple[str | None, float]:
    """AOTInductor-compile ``program`` into ``package`` (a name ending .pt2) and check it against the
    eager predictor on ``inputs``. Returns (None, the largest difference) when the package is good,
    else (why not, NaN), and ``package`` is removed."""
    try:
        torch._inductor.aoti_compile_and_package(program, package_path=str(package))
        compiled = torch._inductor.aoti_load_package(str(package))
        with torch.inference_mode():
            difference = max_difference(compiled, predictor, inputs)
    except Exception as error:  # a missing compiler, an unsupported operator...: the plain program is the fallback
        package.unlink(missing_ok=True)
        first = str(error).strip().splitlines()[0] if str(error).strip() else ""
        return f"AOTInductor compilation failed ({type(error).__name__}: {first[:300]})", math.nan
    if not difference <= TOLERANCE:  # NaN included
        package.unlink(missing_ok=True)
        return f"the compiled program differs from the network by {difference:.3g} (> {TOLERANCE:g})", math.nan
    return None, difference


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike, data: Path, split: str = "test", check: int = 8,
                      device: str = "cpu", compile: bool = False) -> dict:
    """Export for ``device`` (``rmp.training.config.resolve_device``: cpu, cuda, cuda:N, auto; the
    program's weights and steps are on it, so a CUDA program runs on CUDA), check it against the
    eager network on the same device on ``check`` scenes, write ``out`` atomically. ``compile``:
    AOTInductor-compile the checked program (falling back to it, with the reason in the summary's
    ``fallback``). Returns a summary."""
    from rmp.training.config import resolve_device

    device = resolve_device(device)
    predictor, module = load_predictor(checkpoint)
    inputs = check_batches(module, Path(data), split, check)  # masked on the CPU, then moved
    predictor.to(device)
    inputs = [tuple(tensor.to(device) for tensor in example) for example in inputs]
    with torch.no_grad():
        program = torch.export.export(predictor, inputs[0], strict=False)
    difference = max_difference(program.module(), predictor, inputs)
    if math.isnan(difference):
        raise ExportError(f"{checkpoint}: the network or the exported program gives non-finite outputs (NaN or inf) on "
                          f"the {split} scenes of {data}; the checkpoint's weights are damaged or the model diverged")
    if not difference <= TOLERANCE:
        raise ExportError(f"{checkpoint}: the exported program differs from the network by {difference:.3g} (> {TOLERANCE:g})")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.pt2")  # AOTInductor wants the .pt2 suffix
    kind, fallback = "program", None
    try:
        if compile:
            fallback, compiled_difference = compile_program(program, tmp, predictor, inputs)
            if fallback is None:
                kind, difference = "aoti", compiled_difference
        if kind == "program":
            torch.export.save(program, tmp)
            if not max_difference(load_program(tmp), predictor, inputs[:1]) <= TOLERANCE:
                raise ExportError(f"{out}: the saved program does not reload to the same outputs")
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    shapes = {name: list(tensor.shape) for name, tensor in zip(INPUTS, inputs[0])}
    return {"out": str(out), "max_difference": difference, "checked_scenes": len(inputs), "inputs": shapes, "device": str(device),
            "kind": kind, "fallback": fallback}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a fine-tuned or scratch motion-prediction checkpoint (AutoBot)")
    parser.add_argument("out", type=Path, help="the program, e.g. model.pt2 (torch.export.load reads it)")
    from rmp.cli import add_data_arguments
    from rmp.data.cache import count_argument

    add_data_arguments(parser, data_help="data root holding one cache folder per split; the shapes and the check scenes "
                                         "come from ROOT/NAME (--split)")
    parser.add_argument("--check", type=count_argument, default=8, help="scenes on which the program must reproduce the network (>= 1)")
    from rmp.training.config import add_device_argument

    # cpu by default: a program exported for CUDA holds CUDA weights and runs on CUDA only
    add_device_argument(parser, default="cpu", what="the device the program is exported for and checked on (a cuda program runs on CUDA only)")
    parser.add_argument("--compile", action="store_true",
                        help="compile the program ahead of time (AOTInductor: needs a C++ compiler; about a minute), checked "
                             "against the network like the plain one; falls back to the plain program with the reason printed")


def run(args: argparse.Namespace) -> int:
    from rmp.training.config import inference_device

    summary = export_checkpoint(args.checkpoint, args.out, args.data, args.split, args.check, device=inference_device(args),
                                compile=args.compile)
    shapes = ", ".join(f"{name} {shape}" for name, shape in summary["inputs"].items())
    if summary["fallback"]:
        print(f"rmp export: not compiled: {summary['fallback']}; writing the plain program")
    what = "compiled program (AOTInductor)" if summary["kind"] == "aoti" else "program"
    print(f"wrote {summary['out']} for {summary['device']} ({what}): max difference to the network {summary['max_difference']:.2g} on "
          f"{summary['checked_scenes']} scenes; inputs {shapes}")
    return 0
