"""``rmp pretrain | finetune | train | evaluate | predict``.

Every training command takes ``--config FILE`` (repeatable) and ``key=value`` overrides, writes
a run folder (``run_dir``): ``config.yaml``, ``checkpoints/{best,last}.ckpt``, TensorBoard and CSV
logs. ``--resume`` continues the run from ``checkpoints/last.ckpt``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from omegaconf import OmegaConf

from rmp.data.loader import ScenarioDataModule, ScenarioDataset, make_loader
from rmp.scenario import Visibility, to_source_frame
from rmp.training.checkpoints import freeze, load_module, transfer_pretrained
from rmp.training.config import load_config, to_dict
from rmp.training.modules import STAGES, build_metrics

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


def build_trainer(config: dict[str, Any], run_dir: Path, extra_callbacks: list | None = None) -> L.Trainer:
    tcfg = dict(config["trainer"])
    monitor, mode = MONITOR[config["stage"]]
    folder = run_dir / "checkpoints"
    best = ModelCheckpoint(dirpath=folder, filename="best", monitor=monitor, mode=mode, save_top_k=1,
                           save_on_train_epoch_end=False, enable_version_counter=False)
    # the latest state after every validation, whether or not it is the best (for --resume)
    last = ModelCheckpoint(dirpath=folder, filename="last", monitor=None, save_top_k=1,
                           save_on_train_epoch_end=False, enable_version_counter=False)
    # a new version folder per (re)start, so resuming never overwrites the earlier logs
    loggers = [TensorBoardLogger(run_dir / "logs", name="tensorboard"), CSVLogger(run_dir / "logs", name="csv")]
    return L.Trainer(
        default_root_dir=run_dir,
        max_epochs=tcfg.pop("max_epochs"),
        max_time=tcfg.pop("max_time"),
        gradient_clip_val=config["optim"]["grad_clip"],
        callbacks=[best, last, LearningRateMonitor(logging_interval="epoch")] + (extra_callbacks or []),
        logger=loggers,
        deterministic=False,
        num_sanity_val_steps=0,
        **{k: v for k, v in tcfg.items() if v is not None},
    )


def fit(config_node, resume: bool = False) -> dict[str, Any]:
    """Train one stage; returns the run folder, the best checkpoint and the wall time."""
    config = to_dict(config_node)
    run_dir = Path(config["run_dir"])
    last = run_dir / "checkpoints" / "last.ckpt"
    if not resume and last.exists():
        raise FileExistsError(f"{run_dir}: holds a run already; pass --resume to continue it or choose another run_dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(config_node, run_dir / "config.yaml")
    L.seed_everything(config["seed"], workers=True)
    torch.set_float32_matmul_precision("high")
    data = datamodule(config)
    module = build_module(config, data)
    trainer = build_trainer(config, run_dir)
    start = time.perf_counter()
    trainer.fit(module, datamodule=data, ckpt_path=str(last) if resume and last.exists() else None)
    seconds = time.perf_counter() - start
    best = trainer.checkpoint_callback.best_model_path or str(last)
    if not Path(best).exists():
        raise RuntimeError(f"{run_dir}: training ended before the first validation; no checkpoint was written")
    summary = {"run_dir": str(run_dir), "best": best, "last": str(last), "train_seconds": seconds, "epochs": trainer.current_epoch,
               "steps": trainer.global_step}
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


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_root: str | Path,
    split: str = "test",
    task: str | None = None,
    convention: str | None = None,
    agents: str | None = None,
    batch_size: int = 64,
    workers: int = 0,
) -> dict[str, Any]:
    """Metrics of a task checkpoint on one split. ``task`` may switch the evaluation mask
    (e.g. ``occlusion``: history cells the ego could not see are hidden; metrics also on the
    agents occluded at one or more history steps)."""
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
    config = module.config
    dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    if config["mask"]["task"] == "occlusion" and not dataset.cache.has("visibility"):
        raise ValueError(f"{dataset.cache.path}: no occlusion labels; run `rmp label-occlusion {dataset.cache.path}` first")
    module.eval()
    out = collect_predictions(module, dataset, batch_size, workers)
    k = int(config["model"]["num_modes"])
    results: dict[str, Any] = {
        "checkpoint": str(checkpoint), "split": split, "task": config["mask"]["task"], "convention": config["eval"]["convention"],
        "agents": config["eval"]["agents"], "scenarios": len(dataset), "model": config["model"]["name"],
    }

    def score(selection: torch.Tensor) -> dict[str, float]:
        metrics = build_metrics(k=k, convention=config["eval"]["convention"], joint=module.is_joint,
                                miss_threshold=float(config["eval"]["miss_threshold"]), prefix="")
        metrics.update(out["prediction"], out["probabilities"], out["truth"], out["valid"], selection)
        values = {name: float(value) for name, value in metrics.compute().items()}
        values["num_agents"] = int(selection.sum())
        values["num_scenarios"] = int(selection.any(dim=1).sum())
        return values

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
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.max_epochs=3 data.root=data/sumo")
    parser.set_defaults(_default_config=default_config)


def _run_training(args: argparse.Namespace, stage: str, extra: list[str]) -> int:
    files = args.config or [args._default_config]
    config = load_config(files, list(args.overrides) + extra)
    summary = fit(config, resume=args.resume)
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
    parser.add_argument("--out", type=Path, default=None, help="metrics JSON (default: next to the checkpoint)")


def evaluate_run(args: argparse.Namespace) -> int:
    results = evaluate_checkpoint(args.checkpoint, args.data, args.split, args.task, args.convention, args.agents, args.batch_size)
    rows = {"all selected agents": results["metrics"]}
    if "metrics_occluded_agents" in results:
        rows = {"occluded agents": results["metrics_occluded_agents"], "all agents": results["metrics_all_agents"]}
    print(f"{results['model']} on {args.data}/{args.split}, task {results['task']}, {results['convention']} convention")
    print(format_table(rows))
    out = args.out or Path(args.checkpoint).parent.parent / f"metrics_{args.split}_{results['task']}.json"
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")
    return 0


def predict_add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", type=Path, required=True, help="an .npz file")
    parser.add_argument("--batch-size", type=int, default=64)


def predict_run(args: argparse.Namespace) -> int:
    module = load_module(args.checkpoint)
    config = module.config
    dataset = ScenarioDataset(args.data / args.split, config["data"]["max_agents"], config["data"]["max_polylines"])
    module.eval()
    out = collect_predictions(module, dataset, args.batch_size)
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
