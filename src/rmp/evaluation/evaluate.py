"""``rmp evaluate``: the metrics of a task checkpoint on one split, printed as a table and written as JSON.

A checkpoint is followed in one straight line: loaded (``rmp.training.checkpoints.load_module``),
set for inference (``predictions``), run over the split (``collect_predictions``), its modes
combined for ``--scene-modes`` (``rmp.scene_modes``) and scored (``scoring``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

from rmp.cli import add_data_arguments
from rmp.data.loader import ScenarioDataset
from rmp.evaluation.predictions import add_inference_arguments, collect_predictions, compile_network, set_inference_precision, set_threads
from rmp.evaluation.scoring import format_table, metric_sets, score_predictions
from rmp.scene_modes import decode_every_row, scene_level
from rmp.training.checkpoints import load_module
from rmp.training.config import inference_device, resolve_device
from rmp.training.modules import scored_agents


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_root: str | Path,
    split: str = "test",
    task: str | None = None,
    convention: str | None = None,
    agents: str | None = None,
    batch_size: int = 64,
    workers: int = 0,
    predictions: dict[str, torch.Tensor] | None = None,
    collected: dict[str, torch.Tensor] | None = None,
    precision: str = "fp32",
    scene_modes: bool = False,
    device: str = "auto",
    compile: bool = False,
) -> dict[str, Any]:
    """Metrics of a task checkpoint on one split, the network run on ``device`` (``resolve_device``:
    auto, cpu, cuda, cuda:N; the metrics on the CPU). ``task`` may switch the evaluation mask
    (e.g. ``occlusion``: history cells the ego could not see are hidden; metrics also on the
    agents occluded at one or more history steps). ``predictions``: an empty dict receives the
    tensors of ``collect_predictions``, for a caller that analyses them further. ``collected``: the
    tensors an earlier call gave through ``predictions`` for the same checkpoint, split, task and
    agents (the network's outputs do not depend on the convention, only the metrics do): scored
    without running the network again. ``precision``: ``"bf16"`` runs an AutoBot's body in bf16
    (``set_inference_precision``). ``scene_modes``: a marginal model (per-agent modes: HiVT,
    AutoBot-Ego) decodes every row, its modes are combined into K scene-level hypotheses
    (``rmp.scene_modes.combine_marginals``, chosen for the ``agents`` set, default scored) and the
    metrics are the joint ones; ``metrics_per_agent`` keeps the marginal figures of the same agents.
    ``compile``: the network through ``torch.compile``, checked against eager (``CheckedCompile``)."""
    overrides: dict[str, Any] = {}
    if task:
        overrides.setdefault("mask", {})["task"] = task
    paper = convention == "rmp_paper"  # scored after the checkpoint's own metrics are built
    if convention and not paper:
        overrides.setdefault("eval", {})["convention"] = convention
    if agents:
        overrides.setdefault("eval", {})["agents"] = agents
    device = resolve_device(device)
    module = load_module(checkpoint, overrides)
    if module.config["stage"] == "pretrain":
        raise ValueError(f"{checkpoint}: a pretraining checkpoint; evaluate a finetune or scratch run")
    if scene_modes:
        decode_every_row(module, checkpoint)
    config = module.config
    dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    if len(dataset) == 0:
        raise ValueError(f"{dataset.cache.path}: the {split} split holds no scenarios; nothing to evaluate")
    if config["mask"]["task"] == "occlusion" and not dataset.cache.has("visibility"):
        raise ValueError(f"{dataset.cache.path}: no occlusion labels; run `rmp label-occlusion {dataset.cache.path}` first")
    module.eval()
    set_inference_precision(module, precision, checkpoint, device)
    if compile and collected is None:
        compile_network(module, checkpoint)
    if collected is not None and len(collected["agents"]) != len(dataset):
        raise ValueError(f"{dataset.cache.path}: the collected predictions hold {len(collected['agents'])} scenarios, "
                         f"the split {len(dataset)}")
    out = collected if collected is not None else collect_predictions(module, dataset, batch_size, workers, device=device)
    if predictions is not None:
        predictions.update(out)
    time_step = float(module.hparams["time_step"])
    results: dict[str, Any] = {
        "checkpoint": str(checkpoint), "split": split, "task": config["mask"]["task"],
        "convention": "rmp_paper" if paper else config["eval"]["convention"],
        "agents": config["eval"]["agents"] if scene_modes else scored_agents(config), "scenarios": len(dataset),
        "model": config["model"]["name"], "precision": precision, "device": str(device),
    }
    if scene_modes:
        results["scene_modes"] = "combined"
        results["metrics_per_agent"] = score_predictions(out, out["agents"], config, config["eval"]["convention"],
                                                         time_step=time_step)
        out = scene_level(out, int(config["seed"]))
    if paper:
        # every agent with a future, the given ego included, every step counted (rmp.metrics.paper_displacement)
        results["metrics"] = score_predictions(out, out["has_future"], config, "rmp_paper")
        results["note"] = PAPER_NOTE
        return results
    results.update(metric_sets(out, config, time_step, joint=scene_modes or None))
    return results


PAPER_NOTE = ("rmp_paper: the RMP authors' figures, minADE / minFDE over every step of every agent with the given cells "
              "(the shown history, the ego's given future) counted as exact; not a benchmark's definition, for reading "
              "beside the paper only (docs/metrics.md)")


REPORTS = Path("reports")


def default_metrics_path(checkpoint: Path, split: str, task: str) -> Path:
    """Where ``rmp evaluate`` writes its JSON without ``--out``: the run folder for a checkpoint of a
    run (``RUN/checkpoints/best.ckpt`` -> ``RUN/metrics_test_motion.json``); for any other checkpoint
    (a shipped model, a download) ``reports/evaluate/``, named after it (``models/sumo/x.ckpt`` ->
    ``reports/evaluate/x.metrics_test_motion.json``), so nothing is written into a models folder and two
    checkpoints never overwrite each other's figures."""
    name = f"metrics_{split}_{task}.json"
    if checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / name
    return REPORTS / "evaluate" / f"{checkpoint.stem}.{name}"


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a finetune or scratch checkpoint")
    add_data_arguments(parser)
    parser.add_argument("--task", choices=["motion", "conditional", "occlusion"], default=None,
                        help="evaluation mask (default: the task the model was trained for)")
    parser.add_argument("--convention", choices=["argoverse", "nuscenes", "nuscenes_keyframes", "rmp_paper"], default=None,
                        help="metric rules (default: the checkpoint's eval.convention); nuscenes_keyframes: the nuScenes "
                             "challenge's 12 keyframes at 2 Hz only (k = 5, 10; MR at 2 m); rmp_paper: minADE / minFDE over "
                             "every step of every agent, the given ego included, as the RMP paper's conditional table")
    parser.add_argument("--agents", choices=["focal", "scored", "all"], default=None,
                        help="agents scored: the focal agent, the dataset's scored agents, or every valid agent "
                             "(default: the checkpoint's eval.agents)")
    parser.add_argument("--batch-size", type=int, default=64, help="scenarios per forward pass (default %(default)s)")
    parser.add_argument("--scene-modes", action="store_true",
                        help="a marginal model (HiVT, AutoBot-Ego) on the scene-level metrics: every agent decoded, its modes "
                             "combined into K scene hypotheses (rmp.scene_modes), scored on --agents (default scored)")
    parser.add_argument("--out", type=Path, default=None,
                        help="metrics JSON (default: RUN/metrics_SPLIT_TASK.json for a run's checkpoint, else "
                             "reports/evaluate/CKPT.metrics_SPLIT_TASK.json)")
    add_inference_arguments(parser)


def run(args: argparse.Namespace) -> int:
    set_threads(args)
    results = evaluate_checkpoint(args.checkpoint, args.data, args.split, args.task, args.convention, args.agents, args.batch_size,
                                  precision=args.precision, scene_modes=args.scene_modes, device=inference_device(args),
                                  compile=args.compile)
    rows = {"all selected agents": results["metrics"]}
    if "metrics_per_agent" in results:
        rows = {"scene modes (combined)": results["metrics"], "per-agent modes": results["metrics_per_agent"]}
    if "metrics_occluded_agents" in results:
        rows = {"occluded agents": results["metrics_occluded_agents"], "all agents": results["metrics_all_agents"]}
    print(f"{results['model']} on {args.data}/{args.split}, task {results['task']}, {results['convention']} convention")
    print(format_table(rows))
    if results["metrics"].get("nonfinite"):
        print(f"rmp evaluate: warning: {results['metrics']['nonfinite']} scored agents have non-finite predictions (NaN or "
              "inf): each is a miss and minADE / minFDE are infinite; the checkpoint's weights are likely damaged", file=sys.stderr)
    out = args.out or default_metrics_path(Path(args.checkpoint), args.split, results["task"])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out)
    print(f"wrote {out}")
    return 0
