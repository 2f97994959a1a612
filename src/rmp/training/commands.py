"""``rmp pretrain | finetune | train | evaluate | predict``.

Every training command takes ``--config FILE`` (repeatable) and ``key=value`` overrides, writes
a run folder (``run_dir``): ``config.yaml``, ``checkpoints/{best,last}.ckpt``, TensorBoard and CSV
logs. ``--resume`` continues the run from ``checkpoints/last.ckpt`` (or, when that one is damaged,
the newest checkpoint that loads) with the run's own config: a different config is refused, listing
the differing keys, unless ``--allow-change KEY`` names each of them.

Faults: SIGTERM saves ``last.ckpt`` at the stop point and exits 143; a non-finite training loss
stops the run with an error, and no checkpoint holding non-finite weights is ever written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint, Timer
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import OmegaConf

from rmp.data.cache import count_argument
from rmp.data.loader import ScenarioDataModule, ScenarioDataset, make_loader
from rmp.models.registry import is_joint
from rmp.scenario import to_source_frame
from rmp.training.checkpoints import (
    CheckpointError,
    SafeCheckpointIO,
    freeze,
    load_module,
    newest_loadable,
    remove_temporary,
    transfer_pretrained,
)
from rmp.training.config import load_config, resolve_precision, to_dict
from rmp.training.modules import STAGES, build_metrics, scored_agents

log = logging.getLogger(__name__)

MONITOR = {"pretrain": ("val/hidden_min_ade", "min"), "finetune": ("val/min_fde", "min"), "scratch": ("val/min_fde", "min")}


def datamodule(config: dict[str, Any]) -> ScenarioDataModule:
    data = config["data"]
    return ScenarioDataModule(
        data["root"], batch_size=data["batch_size"], eval_batch_size=data["eval_batch_size"],
        max_agents=data["max_agents"], max_polylines=data["max_polylines"], workers=data["workers"],
        seed=config["seed"], limit_train=data["limit_train"],
    )


def build_module(config: dict[str, Any], data: ScenarioDataModule):
    train = data.dataset("train")
    module = STAGES[config["stage"]](config, train.time_step, train.history_steps, train.future_steps)
    tune = config["finetune"]
    if config["stage"] == "finetune":
        if not tune["pretrained"]:
            raise ValueError("finetune needs finetune.pretrained=PATH/TO/pretrain.ckpt")
        prefixes = tuple(module.network.encoder_prefixes)
        copied = transfer_pretrained(module.network, tune["pretrained"], prefixes, init_decoder=bool(tune["init_decoder"]))
        log.info("took %d tensors from %s", len(copied), tune["pretrained"])
        if tune["freeze_encoder"]:
            log.info("froze %d encoder parameters", freeze(module.network, prefixes))
    return module


SIGTERM_EXIT = 143  # 128 + SIGTERM, what a shell reports for a job stopped by the signal


class NonFiniteError(RuntimeError):
    pass


class Terminated(RuntimeError):
    """Training stopped by SIGTERM (a checkpoint was saved at the stop point)."""


def _non_finite_parameters(module) -> list[str]:
    return [name for name, param in module.named_parameters() if not torch.isfinite(param).all()]


class StopOnNonFinite(Callback):
    """Stop at the first non-finite training loss, before the optimiser step spreads it to the weights
    (cheaper than ``detect_anomaly``: one check per batch)."""

    def on_before_backward(self, trainer, pl_module, loss) -> None:
        if not torch.isfinite(loss.detach()).all():
            raise NonFiniteError(
                f"training loss is {float(loss.detach().float().mean())} at step {trainer.global_step} "
                f"(epoch {trainer.current_epoch}); stopped before the weights were touched; the checkpoints keep the "
                "last finite state. Check the data (`rmp data verify CACHE`) or lower optim.lr"
            )


class ValidateAtMaxSteps(Callback):
    """End a step-limited run (``trainer.max_steps``) with a validation, so its final state is
    checkpointed as a time-limited one is (Lightning validates when a run is stopped, as the
    ``max_time`` Timer does, but not when it reaches ``max_steps`` between validation intervals)."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if 0 < trainer.max_steps <= trainer.global_step:
            trainer.should_stop = True


class FiniteCheckpoint(ModelCheckpoint):
    """A ``ModelCheckpoint`` that never writes non-finite weights, nor a "best" with a non-finite score."""

    def _save_checkpoint(self, trainer, filepath: str) -> None:
        bad = _non_finite_parameters(trainer.lightning_module)
        if bad:
            raise NonFiniteError(f"{filepath}: not written: non-finite weights ({bad[:3]}) at step {trainer.global_step}")
        if self.monitor is not None:
            score = trainer.callback_metrics.get(self.monitor)
            if score is not None and not math.isfinite(float(score)):
                raise NonFiniteError(f"{filepath}: not written: {self.monitor} is {float(score)} at step {trainer.global_step}")
        super()._save_checkpoint(trainer, filepath)


class CheckpointOnSigterm(Callback):
    """On SIGTERM (how batch schedulers stop jobs) save ``last.ckpt`` at the stop point."""

    def __init__(self, path: Path):
        self.path = path
        self.saved = False

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if isinstance(exception, SIGTERMException) and trainer.global_step > 0 and not _non_finite_parameters(pl_module):
            trainer.save_checkpoint(self.path)
            self.saved = True


def build_trainer(config: dict[str, Any], run_dir: Path, extra_callbacks: list | None = None) -> L.Trainer:
    tcfg = dict(config["trainer"])
    monitor, mode = MONITOR[config["stage"]]
    folder = run_dir / "checkpoints"
    best = FiniteCheckpoint(dirpath=folder, filename="best", monitor=monitor, mode=mode, save_top_k=1,
                            save_on_train_epoch_end=False, enable_version_counter=False)
    # the latest state after every validation, whether or not it is the best (for --resume)
    last = FiniteCheckpoint(dirpath=folder, filename="last", monitor=None, save_top_k=1,
                            save_on_train_epoch_end=False, enable_version_counter=False)
    guards = [StopOnNonFinite(), CheckpointOnSigterm(folder / "last.ckpt")]
    # a new version folder per (re)start, so resuming never overwrites the earlier logs
    loggers = [TensorBoardLogger(run_dir / "logs", name="tensorboard"), CSVLogger(run_dir / "logs", name="csv")]
    # trainer.max_time, and the training time of the run: Lightning's Timer keeps it in the checkpoint,
    # so a resumed run's time counts every start, not the last one only
    timer = Timer(duration=tcfg.pop("max_time"), interval="step", verbose=False)
    tcfg["precision"] = resolve_precision(tcfg.get("precision"), str(tcfg.get("accelerator") or "auto"))
    return L.Trainer(
        default_root_dir=run_dir,
        max_epochs=tcfg.pop("max_epochs"),
        gradient_clip_val=config["optim"]["grad_clip"],
        callbacks=[best, last, timer, ValidateAtMaxSteps(), LearningRateMonitor(logging_interval="epoch")] + guards + (extra_callbacks or []),
        plugins=[SafeCheckpointIO()],
        logger=loggers,
        deterministic=False,
        num_sanity_val_steps=0,
        **{k: v for k, v in tcfg.items() if v is not None},
    )


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(_flatten(value, f"{prefix}{key}." if isinstance(value, dict) and value else f"{prefix}{key}"))
    return out


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two configs (missing on one side counts)."""
    a, b = _flatten(old), _flatten(new)
    return sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))


# what may differ on --resume without being named: the budget (extending a run is what resuming is
# for) and how the run is shown or fed, none of which changes what is trained
RESUMABLE_KEYS = ("trainer.max_epochs", "trainer.max_time", "trainer.enable_progress_bar", "trainer.enable_model_summary",
                  "trainer.log_every_n_steps", "data.workers")


def check_resume_config(run_dir: Path, config: dict[str, Any], allow_change: list[str] = ()) -> None:
    """Refuse to resume ``run_dir`` with a config other than its own, except for ``RESUMABLE_KEYS``
    and the keys allowed (a key, or a group such as ``trainer``)."""
    path = run_dir / "config.yaml"
    if not path.exists():
        return
    try:
        old = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as error:
        raise ValueError(f"{path}: unreadable run config ({type(error).__name__}: {error})") from None
    changed = config_changes(old, config)
    allowed = tuple(allow_change) + RESUMABLE_KEYS
    refused = [k for k in changed if not any(k == a or k.startswith(a + ".") for a in allowed)]
    if refused:
        flat_old, flat_new = _flatten(old), _flatten(config)
        listed = "; ".join(f"{k}: {flat_old.get(k, '<absent>')!r} -> {flat_new.get(k, '<absent>')!r}" for k in refused[:20])
        flags = " ".join(f"--allow-change {k}" for k in refused[:20])
        raise ValueError(f"{run_dir}: --resume with a config that differs from {path} in {len(refused)} keys ({listed}); "
                         f"resume with the same config, or pass {flags} if the change is intended")


def fit(config_node, resume: bool = False, allow_change: list[str] = ()) -> dict[str, Any]:
    """Train one stage; returns the run folder, the best checkpoint and the wall time.

    Raises ``Terminated`` after a SIGTERM (``last.ckpt`` then holds the stop point) and
    ``NonFiniteError`` on a non-finite loss."""
    config = to_dict(config_node)
    run_dir = Path(config["run_dir"])
    folder = run_dir / "checkpoints"
    last = folder / "last.ckpt"
    if not resume and last.exists():
        raise FileExistsError(f"{run_dir}: holds a run already; pass --resume to continue it or choose another run_dir")
    if folder.exists():
        remove_temporary(folder)  # left by a save that was killed
    start_from = None
    if resume:
        check_resume_config(run_dir, config, allow_change)
        if folder.exists() and any(folder.glob("*.ckpt")):
            start_from = newest_loadable(folder)
            if start_from is None:
                raise CheckpointError(f"{folder}: no checkpoint there loads (see the warnings above); start a new run_dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(config_node, run_dir / "config.yaml")
    L.seed_everything(config["seed"], workers=True)
    torch.set_float32_matmul_precision("high")
    data = datamodule(config)
    module = build_module(config, data)
    trainer = build_trainer(config, run_dir)
    start = time.perf_counter()
    try:
        trainer.fit(module, datamodule=data, ckpt_path=str(start_from) if start_from else None, weights_only=True)
    except SIGTERMException:
        guard = next(c for c in trainer.callbacks if isinstance(c, CheckpointOnSigterm))
        where = f"saved {guard.path} at step {trainer.global_step}" if guard.saved else "no checkpoint saved (no step done yet)"
        raise Terminated(f"{run_dir}: stopped by SIGTERM; {where}; continue with --resume") from None
    this_start = time.perf_counter() - start
    # the time in training over every start of the run (Timer state in the checkpoints); a run resumed
    # from a checkpoint written before the Timer was kept counts from that checkpoint on
    timer = next(callback for callback in trainer.callbacks if isinstance(callback, Timer))
    seconds = float(timer.time_elapsed("train"))
    best = trainer.checkpoint_callback.best_model_path or str(last)
    if not Path(best).exists():
        raise RuntimeError(f"{run_dir}: training ended before the first validation; no checkpoint was written")
    summary = {"run_dir": str(run_dir), "best": best, "last": str(last), "train_seconds": seconds, "epochs": trainer.current_epoch,
               "steps": trainer.global_step, "this_start_seconds": this_start,
               "precision": str(trainer.precision)}  # trainer.precision=auto resolved (resolve_precision)
    summary["global_rank"] = trainer.global_rank
    if trainer.is_global_zero:
        (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


# --------------------------------------------------------------------------- evaluation


def collect_predictions(module, dataset: ScenarioDataset, batch_size: int, workers: int = 0, precision: str = "32-true"):
    """Run the module over a dataset; returns concatenated tensors of its predict_step."""
    trainer = L.Trainer(accelerator="cpu", devices=1, precision=precision, logger=False, enable_checkpointing=False,
                        enable_progress_bar=True, enable_model_summary=False)
    loader = make_loader(dataset, batch_size, shuffle=False, workers=workers)
    parts = trainer.predict(module, dataloaders=loader)
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def score_predictions(
    out: dict[str, torch.Tensor], selection: torch.Tensor, config: dict[str, Any], convention: str, joint: bool | None = None
) -> dict[str, float]:
    """The metrics of collected predictions (``collect_predictions``) on the agents ``selection`` [B, N']
    that have a future, with the number of agents and scenarios scored; ``joint`` (default: the
    model's kind) adds the scene-level metrics, for scene-level probabilities [B, K]."""
    chosen = selection & out["has_future"]
    joint = is_joint(config["model"]["name"]) if joint is None else joint
    metrics = build_metrics(k=int(config["model"]["num_modes"]), convention=convention, joint=joint,
                            miss_threshold=float(config["eval"]["miss_threshold"]), prefix="")
    metrics.update(out["prediction"], out["probabilities"], out["truth"], out["valid"], chosen)
    values = {name: float(value) for name, value in metrics.compute().items()}
    values["num_agents"] = int(chosen.sum())
    values["num_scenarios"] = int(chosen.any(dim=1).sum())
    return values


def decode_every_row(module, checkpoint: str | Path) -> None:
    """Make a marginal task module (per-agent modes) decode every row, scored on ``eval.agents``."""
    if module.is_joint:
        raise ValueError(f"{checkpoint}: {module.config['model']['name']} predicts scene-level modes already; "
                         "scene modes are for a marginal model")
    module.decode_agents = "all"


def scene_level(out: dict[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
    """Collected per-agent predictions of every row (``decode_every_row``) -> K scene-level
    hypotheses (``rmp.scene_modes.combine_marginals``; draws seeded), chosen for the evaluation set
    as known without the future (``candidates``), so the hypotheses never depend on future cells."""
    from rmp.scene_modes import combine_marginals

    generator = torch.Generator().manual_seed(seed)
    combined = combine_marginals(out["prediction"], out["probabilities"], out["candidates"], generator=generator)
    return {**out, "prediction": combined["loc"], "probabilities": combined["probabilities"]}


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
) -> dict[str, Any]:
    """Metrics of a task checkpoint on one split. ``task`` may switch the evaluation mask
    (e.g. ``occlusion``: history cells the ego could not see are hidden; metrics also on the
    agents occluded at one or more history steps). ``predictions``: an empty dict receives the
    tensors of ``collect_predictions``, for a caller that analyses them further. ``collected``: the
    tensors an earlier call gave through ``predictions`` for the same checkpoint, split, task and
    agents (the network's outputs do not depend on the convention, only the metrics do): scored
    without running the network again. ``precision``: ``"bf16"`` runs an AutoBot's body in bf16
    (``set_inference_precision``). ``scene_modes``: a marginal model (per-agent modes: HiVT,
    AutoBot-Ego) decodes every row, its modes are combined into K scene-level hypotheses
    (``rmp.scene_modes.combine_marginals``, chosen for the ``agents`` set, default scored) and the
    metrics are the joint ones; ``metrics_per_agent`` keeps the marginal figures of the same agents."""
    overrides: dict[str, Any] = {}
    if task:
        overrides.setdefault("mask", {})["task"] = task
    if convention:
        overrides.setdefault("eval", {})["convention"] = convention
    if agents:
        overrides.setdefault("eval", {})["agents"] = agents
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
    set_inference_precision(module, precision, checkpoint)
    if collected is not None and len(collected["agents"]) != len(dataset):
        raise ValueError(f"{dataset.cache.path}: the collected predictions hold {len(collected['agents'])} scenarios, "
                         f"the split {len(dataset)}")
    out = collected if collected is not None else collect_predictions(module, dataset, batch_size, workers)
    if predictions is not None:
        predictions.update(out)
    results: dict[str, Any] = {
        "checkpoint": str(checkpoint), "split": split, "task": config["mask"]["task"], "convention": config["eval"]["convention"],
        "agents": config["eval"]["agents"] if scene_modes else scored_agents(config), "scenarios": len(dataset),
        "model": config["model"]["name"], "precision": precision,
    }
    if scene_modes:
        results["scene_modes"] = "combined"
        results["metrics_per_agent"] = score_predictions(out, out["agents"], config, config["eval"]["convention"])
        out = scene_level(out, int(config["seed"]))

    def score(selection: torch.Tensor) -> dict[str, float]:
        return score_predictions(out, selection, config, config["eval"]["convention"], joint=scene_modes or None)

    results["metrics"] = score(out["agents"])
    if config["mask"]["task"] == "occlusion":
        occluded = out["occluded_in_history"] & out["has_future"]
        results["metrics_occluded_agents"] = score(occluded)
        results["metrics_all_agents"] = score(out["has_future"])
    return results


def format_table(rows: dict[str, dict[str, float]], keys: list[str] | None = None) -> str:
    """A plain-text table: one row per run, one column per metric."""
    keys = keys or sorted({k for r in rows.values() for k in r})
    width = max([len(n) for n in rows] + [8])
    lines = [f"{'':<{width}}  " + "  ".join(f"{k:>12}" for k in keys)]
    for name, values in rows.items():
        cells = []
        for key in keys:
            value = values.get(key)
            cells.append(f"{value:>12.4f}" if isinstance(value, float) else f"{str(value) if value is not None else '-':>12}")
        lines.append(f"{name:<{width}}  " + "  ".join(cells))
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def _add_training_arguments(parser: argparse.ArgumentParser, default_config: str) -> None:
    parser.add_argument("--config", action="append", default=None, help=f"YAML config(s), merged in order (default {default_config})")
    parser.add_argument("--resume", action="store_true", help="continue the run in run_dir from its last checkpoint")
    parser.add_argument("--allow-change", action="append", default=[], metavar="KEY",
                        help="with --resume: a config key (or group, e.g. trainer) that may differ from the run's config")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.max_epochs=3 data.root=data/sumo")
    parser.set_defaults(_default_config=default_config)


def _run_training(args: argparse.Namespace, stage: str, extra: list[str]) -> int:
    files = args.config or [args._default_config]
    config = load_config(files, list(args.overrides) + extra)
    try:
        summary = fit(config, resume=args.resume, allow_change=args.allow_change)
    except Terminated as stop:
        print(f"rmp: {stop}", file=sys.stderr)
        return SIGTERM_EXIT
    if summary["global_rank"] == 0:
        print(json.dumps(summary, indent=2))
    return 0


def pretrain_add_arguments(parser):
    _add_training_arguments(parser, "sumo/autobot_joint/pretrain.yaml")


def pretrain_run(args):
    return _run_training(args, "pretrain", ["stage=pretrain"])


def finetune_add_arguments(parser):
    _add_training_arguments(parser, "sumo/autobot_joint/finetune.yaml")


def finetune_run(args):
    return _run_training(args, "finetune", ["stage=finetune"])


def train_add_arguments(parser):
    _add_training_arguments(parser, "sumo/autobot_joint/scratch.yaml")


def train_run(args):
    return _run_training(args, "scratch", ["stage=scratch"])


def evaluate_add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a finetune or scratch checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="data root with train/val/test caches")
    parser.add_argument("--split", default="test")
    parser.add_argument("--task", choices=["motion", "conditional", "occlusion"], default=None,
                        help="evaluation mask (default: the task the model was trained for)")
    parser.add_argument("--convention", choices=["argoverse", "nuscenes"], default=None)
    parser.add_argument("--agents", choices=["focal", "scored", "all"], default=None)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--scene-modes", action="store_true",
                        help="a marginal model (HiVT, AutoBot-Ego) on the scene-level metrics: every agent decoded, its modes "
                             "combined into K scene hypotheses (rmp.scene_modes), scored on --agents (default scored)")
    parser.add_argument("--out", type=Path, default=None, help="metrics JSON (default: next to the checkpoint)")
    _inference_arguments(parser)


def _inference_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=count_argument, default=None,
                        help="torch threads (default: torch's); 1 keeps latency steady when other processes share the cores")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="bf16: an AutoBot's weights and activations in bf16 except the layers that read and write "
                             "positions (faster on CPUs with bf16 matrix units; positions within a few mm on average)")


PRECISIONS = ("fp32", "bf16")


def set_inference_precision(module, precision: str, checkpoint: str | Path) -> None:
    """``precision="bf16"``: cast an AutoBot module's body to bf16 (``rmp.models.autobot.body_to``) for
    inference; its inputs and outputs stay fp32 metres. ``"fp32"`` leaves it as it is."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return
    from rmp.models.autobot import AutoBot, body_to

    if not isinstance(module.network, AutoBot):
        raise ValueError(f"{checkpoint}: --precision {precision} is for AutoBot networks; "
                         f"{type(module.network).__name__} runs in fp32")
    from rmp.training.config import native_bf16

    device = next(module.network.parameters()).device.type
    if not native_bf16(device):
        warnings.warn(f"--precision {precision}: this {device.upper()} has no bf16 matrix units (AMX), so PyTorch "
                      "emulates bf16 and inference is several times slower than fp32 (5x measured on an AVX2 CPU); "
                      "--precision fp32 is the fast choice here", stacklevel=2)
    body_to(module.network, torch.bfloat16)


def _set_threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)


def default_metrics_path(checkpoint: Path, split: str, task: str) -> Path:
    """Where ``rmp evaluate`` writes its JSON without ``--out``: the run folder for a checkpoint of a
    run (``RUN/checkpoints/best.ckpt`` -> ``RUN/metrics_test_motion.json``); beside any other
    checkpoint, named after it (``models/sumo/x.ckpt`` -> ``models/sumo/x.metrics_test_motion.json``),
    so two checkpoints of one folder never overwrite each other's figures."""
    name = f"metrics_{split}_{task}.json"
    if checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / name
    return checkpoint.with_name(f"{checkpoint.stem}.{name}")


def evaluate_run(args: argparse.Namespace) -> int:
    _set_threads(args)
    results = evaluate_checkpoint(args.checkpoint, args.data, args.split, args.task, args.convention, args.agents, args.batch_size,
                                  precision=args.precision, scene_modes=args.scene_modes)
    rows = {"all selected agents": results["metrics"]}
    if "metrics_per_agent" in results:
        rows = {"scene modes (combined)": results["metrics"], "per-agent modes": results["metrics_per_agent"]}
    if "metrics_occluded_agents" in results:
        rows = {"occluded agents": results["metrics_occluded_agents"], "all agents": results["metrics_all_agents"]}
    print(f"{results['model']} on {args.data}/{args.split}, task {results['task']}, {results['convention']} convention")
    print(format_table(rows))
    out = args.out or default_metrics_path(Path(args.checkpoint), args.split, results["task"])
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


def predict_add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", type=Path, required=True, help="an .npz file")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--scene-modes", action="store_true",
                        help="a marginal model's predictions as K scene-level hypotheses of every scored agent "
                             "(probabilities [B, K]; rmp.scene_modes), e.g. for a multi-world benchmark")
    _inference_arguments(parser)


def predict_run(args: argparse.Namespace) -> int:
    _set_threads(args)
    module = load_module(args.checkpoint)
    config = module.config
    dataset = ScenarioDataset(args.data / args.split, config["data"]["max_agents"], config["data"]["max_polylines"])
    if len(dataset) == 0:
        raise ValueError(f"{dataset.cache.path}: the {args.split} split holds no scenarios; nothing to predict")
    module.eval()
    set_inference_precision(module, args.precision, args.checkpoint)
    if args.scene_modes:
        decode_every_row(module, args.checkpoint)
    out = collect_predictions(module, dataset, args.batch_size)
    if args.scene_modes:
        out = scene_level(out, int(config["seed"]))
    frames = out["frame"].numpy()
    scene = out["prediction"].numpy()  # [B, K, N, Tf, 2] in each scene's frame
    source = np.stack([to_source_frame(scene[i], frames[i]) for i in range(len(scene))]).astype(np.float32)
    ids, tracks = [], []
    for index in out["index"].tolist():
        shard, row = dataset.cache.locate(index)
        arrays = dataset.cache._shard(shard)
        ids.append(str(arrays["scenario_id"][row]))
        tracks.append(np.asarray(arrays["track_ids"][row, : scene.shape[2]]))
    tracks = np.stack(tracks)
    tmp = args.out.with_name(args.out.name + ".tmp.npz")
    np.savez(tmp, prediction=source, probabilities=out["probabilities"].numpy(), agents=out["agents"].numpy(),
             scenario_id=np.array(ids), track_ids=tracks)
    tmp.replace(args.out)
    print(f"wrote {args.out}: {len(ids)} scenarios, predictions [B, K, N, T, 2] in the source frame")
    return 0
