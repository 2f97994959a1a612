"""``rmp pretrain | finetune | train``: training a stage, and resuming it (``rmp evaluate`` and ``rmp predict``
read the checkpoints: ``rmp.evaluation``).

Every training command takes ``--config FILE`` (repeatable) and ``key=value`` overrides, writes
a run folder (``run_dir``): ``config.yaml``, ``checkpoints/{best,last}.ckpt``, CSV logs and those of
the experiment logger (``trainer.logger``: TensorBoard by default). ``--resume`` continues the run from ``checkpoints/last.ckpt`` (or, when that one is damaged
or slim, the newest checkpoint that resumes) with the run's own config: a config other than the
one stored in that checkpoint and in ``config.yaml`` is refused, listing the differing keys, unless
``--allow-change KEY`` names each of them; a checkpoint of another stage is always refused.

``trainer.early_stopping: {monitor, patience, min_delta}`` trains until validation stops improving
(Lightning's ``EarlyStopping``; ``trainer.max_steps`` stays the safety net) and ``best.ckpt`` then follows
its monitor; ``train_summary.json`` records the steps done, the best checkpoint's step and value and why
training stopped (``plateau``, ``cap``, ``budget`` or ``time``: ``stop_reason``).

Faults: SIGTERM (to the main process or its whole group, loader workers included) saves
``last.ckpt`` at the stop point and exits 143, SIGINT (Ctrl+C) likewise with 130; the resumed run
is the run that was not stopped (the training order's position is in the checkpoint). A non-finite
training loss stops the run with an error, and no checkpoint holding non-finite weights is ever written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, EMAWeightAveraging, LearningRateMonitor, ModelCheckpoint, Timer
from lightning.pytorch.callbacks.early_stopping import EarlyStoppingReason
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import OmegaConf

from rmp.data.loader import ScenarioDataModule
from rmp.training.checkpoints import (
    CheckpointError,
    SafeCheckpointIO,
    freeze,
    newest_resumable,
    read_checkpoint,
    remove_temporary,
    transfer_pretrained,
)
from rmp.training.config import (
    check_pretrained,
    load_config,
    logger_choice,
    quiet_lightning,
    resolve_accelerator,
    resolve_precision,
    to_dict,
)
from rmp.training.modules import STAGES, plateau_schedule


log = logging.getLogger(__name__)

MONITOR = {"pretrain": ("val/hidden_min_ade", "min"), "finetune": ("val/min_fde", "min"), "scratch": ("val/min_fde", "min")}


def datamodule(config: dict[str, Any]) -> ScenarioDataModule:
    data = config["data"]
    return ScenarioDataModule(
        data["root"], batch_size=data["batch_size"], eval_batch_size=data["eval_batch_size"],
        max_agents=data["max_agents"], max_polylines=data["max_polylines"], workers=data["workers"],
        seed=config["seed"], limit_train=data["limit_train"], limit_order=data.get("limit_order") or "first",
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
SIGINT_EXIT = 130  # 128 + SIGINT


class NonFiniteError(RuntimeError):
    pass


class Terminated(RuntimeError):
    """Training stopped by SIGTERM or SIGINT (a checkpoint was saved at the stop point); ``exit_code``
    is the shell's for that signal."""

    def __init__(self, message: str, exit_code: int = SIGTERM_EXIT):
        super().__init__(message)
        self.exit_code = exit_code


class SigintAsSigterm:
    """While installed (main thread only), SIGINT (Ctrl+C) stops training as SIGTERM does: Lightning
    finishes the step in flight and stops, ``CheckpointOnSigterm`` saves. A KeyboardInterrupt would
    stop it anywhere, an optimiser step half done included. A second SIGINT interrupts at once."""

    def __init__(self):
        self.received = False  # the first SIGINT: training stops at the next step's end
        self.forced = False  # a second one (or one before training started): interrupted at once
        self._previous = None

    def __enter__(self) -> "SigintAsSigterm":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)

    def _handle(self, signum, frame) -> None:
        sigterm = signal.getsignal(signal.SIGTERM)  # Lightning's, while the trainer runs
        if self.received or not callable(sigterm):
            self.forced = True
            raise KeyboardInterrupt
        self.received = True
        sigterm(signum, frame)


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
    """On SIGTERM (how batch schedulers stop jobs) or SIGINT (``SigintAsSigterm``) save ``last.ckpt``
    at the stop point, with the training order's position (``ScenarioDataModule.state_dict``)."""

    def __init__(self, path: Path):
        self.path = path
        self.saved = False

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if isinstance(exception, SIGTERMException) and trainer.global_step > 0 and not _non_finite_parameters(pl_module):
            trainer.save_checkpoint(self.path)
            self.saved = True


def checkpoint_monitor(config: dict[str, Any]) -> tuple[str, str]:
    """(metric, mode) the best checkpoint follows: ``trainer.early_stopping.monitor`` when early stopping
    names one (so ``best.ckpt`` is the state the plateau is measured from), else the stage's ``MONITOR``."""
    monitor, mode = MONITOR[config["stage"]]
    early = config["trainer"].get("early_stopping") or {}
    return early.get("monitor") or monitor, mode


def stop_reason(trainer: L.Trainer) -> str:
    """Why a finished training stopped: ``plateau`` (early stopping's patience ran out), ``time``
    (``trainer.max_time``), ``cap`` (``trainer.max_steps`` with early stopping: the safety net),
    ``budget`` (``trainer.max_steps`` or ``max_epochs`` of a fixed budget)."""
    early = next((c for c in trainer.callbacks if isinstance(c, EarlyStopping)), None)
    if early is not None and early.stopping_reason == EarlyStoppingReason.PATIENCE_EXHAUSTED:
        return "plateau"
    timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
    remaining = None if timer is None else timer.time_remaining("train")
    if remaining is not None and remaining <= 0:
        return "time"
    return "budget" if early is None else "cap"


def experiment_loggers(choice: str, run_dir: Path) -> list:
    """The loggers of a run: the experiment tracker ``trainer.logger`` names (``tensorboard``: RUN/logs/
    tensorboard; ``wandb``: Weights & Biases, offline with ``WANDB_MODE=offline``, the project
    ``WANDB_PROJECT`` or rmp; ``none``), then the CSV logs (RUN/logs/csv) in every case: ``rmp plot
    curves``, the demo's curves and the studies' validation curves read them (``rmp.plots.curves``)."""
    # a new version folder per (re)start, so resuming never overwrites the earlier logs
    csv = CSVLogger(run_dir / "logs", name="csv")
    choice = logger_choice(choice)
    if choice == "tensorboard":
        return [TensorBoardLogger(run_dir / "logs", name="tensorboard"), csv]
    if choice == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ValueError("trainer.logger=wandb needs the wandb package: pip install wandb (then `wandb login`, or "
                             "WANDB_MODE=offline to log to RUN/logs/wandb only); or trainer.logger=tensorboard") from None
        from lightning.pytorch.loggers import WandbLogger

        # WandbLogger leaves WANDB_MODE (offline, disabled) to wandb, which reads it
        return [WandbLogger(name=run_dir.name, project=os.environ.get("WANDB_PROJECT") or "rmp", save_dir=str(run_dir / "logs")), csv]
    return [csv]


def build_trainer(config: dict[str, Any], run_dir: Path, extra_callbacks: list | None = None) -> L.Trainer:
    """The Lightning Trainer of a run: rmp's callbacks, checkpoint writer and loggers, and every
    ``trainer.*`` key of the config passed once, as given (a key set there wins over what rmp
    derives: ``trainer.gradient_clip_val`` over ``optim.grad_clip``); ``trainer.max_time`` goes to a
    Timer, ``trainer.logger`` to ``experiment_loggers``; ``accelerator`` and ``precision`` resolved
    (``resolve_accelerator``, ``resolve_precision``)."""
    quiet_lightning()
    tcfg = {key: value for key, value in config["trainer"].items() if value is not None}
    monitor, mode = checkpoint_monitor(config)
    folder = run_dir / "checkpoints"
    # trainer.early_stopping: stop after `patience` validations without an improvement of more than
    # `min_delta` in the monitored metric (the best checkpoint follows the same metric); checked at
    # every validation, mid-epoch ones included
    early = tcfg.pop("early_stopping", None)
    stoppers = [] if early is None else [
        EarlyStopping(monitor=monitor, mode=mode, patience=int(early["patience"]), min_delta=float(early.get("min_delta") or 0.0),
                      check_on_train_epoch_end=False, verbose=False)]
    best = FiniteCheckpoint(dirpath=folder, filename="best", monitor=monitor, mode=mode, save_top_k=1,
                            save_on_train_epoch_end=False, enable_version_counter=False)
    # the latest state after every validation, whether or not it is the best (for --resume)
    last = FiniteCheckpoint(dirpath=folder, filename="last", monitor=None, save_top_k=1,
                            save_on_train_epoch_end=False, enable_version_counter=False)
    guards = [StopOnNonFinite(), CheckpointOnSigterm(folder / "last.ckpt")]
    schedule = plateau_schedule(config, monitor, mode)  # optim.schedule=plateau: the rate follows the same metric
    schedules = [] if schedule is None else [schedule]
    # optim.ema_decay: validation and checkpoints see the weights' moving average (the live ones are
    # kept in the checkpoint as current_model_state for --resume)
    decay = config["optim"].get("ema_decay")
    averaging = [] if decay is None else [EMAWeightAveraging(decay=float(decay))]
    loggers = experiment_loggers(config["trainer"].get("logger", "tensorboard"), run_dir)
    tcfg.pop("logger", None)
    # trainer.max_time, and the training time of the run: Lightning's Timer keeps it in the checkpoint,
    # so a resumed run's time counts every start, not the last one only
    timer = Timer(duration=tcfg.pop("max_time", None), interval="step", verbose=False)
    tcfg["accelerator"] = resolve_accelerator(tcfg.get("accelerator"))
    tcfg["precision"] = resolve_precision(tcfg.get("precision", "32-true"), str(tcfg["accelerator"]))
    options = {"gradient_clip_val": config["optim"]["grad_clip"], "deterministic": False, "num_sanity_val_steps": 0, **tcfg}
    return L.Trainer(
        default_root_dir=run_dir,
        callbacks=[best, last, timer, ValidateAtMaxSteps(), LearningRateMonitor(logging_interval="epoch")] + stoppers + schedules + averaging + guards
        + (extra_callbacks or []),
        plugins=[SafeCheckpointIO()],
        logger=loggers,
        **options,
    )


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(_flatten(value, f"{prefix}{key}." if isinstance(value, dict) and value else f"{prefix}{key}"))
    return out


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two configs (missing on one side counts, except a key
    the old config lacks that is null in the new one: an option added since the run started, left
    off, such as ``trainer.early_stopping``)."""
    a, b = _flatten(old), _flatten(new)
    return sorted(k for k in set(a) | set(b)
                  if a.get(k, "<absent>") != b.get(k, "<absent>") and not (k not in a and b[k] is None))


# what may differ on --resume without being named: the budget (extending a run is what resuming is
# for) and how the run is shown, logged, fed or placed (a CPU run goes on on a GPU), none of which
# changes what is trained
RESUMABLE_KEYS = ("trainer.max_epochs", "trainer.max_time", "trainer.enable_progress_bar", "trainer.enable_model_summary",
                  "trainer.log_every_n_steps", "trainer.logger", "trainer.accelerator", "data.workers")


COMMANDS = {"pretrain": "rmp pretrain", "finetune": "rmp finetune", "scratch": "rmp train"}


def _refuse_changes(run_dir: Path, old: dict[str, Any], source: str, config: dict[str, Any], allow_change) -> None:
    """Refuse a config other than ``old`` (read from ``source``), except for ``RESUMABLE_KEYS`` and
    the keys allowed (a key, or a group such as ``trainer``); the stage never changes."""
    changed = config_changes(old, config)
    allowed = tuple(allow_change) + RESUMABLE_KEYS
    refused = [k for k in changed if k == "stage" or not any(k == a or k.startswith(a + ".") for a in allowed)]
    if "stage" in refused:
        raise ValueError(f"{run_dir}: {source} is a {old.get('stage')!r} run, this is {COMMANDS.get(config['stage'], config['stage'])} "
                         f"(stage {config['stage']!r}); resume it with {COMMANDS.get(old.get('stage'), 'the command of its stage')}, "
                         "or start a new run_dir")
    if refused:
        flat_old, flat_new = _flatten(old), _flatten(config)
        listed = "; ".join(f"{k}: {flat_old.get(k, '<absent>')!r} -> {flat_new.get(k, '<absent>')!r}" for k in refused[:20])
        flags = " ".join(f"--allow-change {k}" for k in refused[:20])
        raise ValueError(f"{run_dir}: --resume with a config that differs from {source} in {len(refused)} keys ({listed}); "
                         f"resume with the same config, or pass {flags} if the change is intended")


def _read_run_config(path: Path) -> tuple[dict[str, Any] | None, str]:
    """``config.yaml`` as a dict, or None and why it is not one."""
    try:
        old = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as error:
        return None, f"unreadable ({type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''})"
    if not isinstance(old, dict) or not old:
        return None, "empty or not a mapping of config groups (a write that did not finish?)"
    return old, ""


def check_resume_config(run_dir: Path, config: dict[str, Any], allow_change: list[str] = (),
                        checkpoint: Path | None = None, stored: dict[str, Any] | None = None) -> None:
    """Refuse to resume ``run_dir`` with a config other than its own: the one stored in the
    ``checkpoint`` resumed from (``stored``, its hyperparameters' config) and ``config.yaml``.
    A ``config.yaml`` that is empty or unreadable is passed over (with a warning) when a checkpoint's
    config was compared, and refused when there is none."""
    if stored is not None:
        _refuse_changes(run_dir, stored, str(checkpoint), config, allow_change)
    path = run_dir / "config.yaml"
    if not path.exists():
        return
    old, problem = _read_run_config(path)
    if old is None:
        if stored is None:
            raise ValueError(f"{path}: {problem}, and {run_dir} holds no checkpoint to compare the config with; "
                             f"remove {path} to start the run afresh there, or start a new run_dir")
        log.warning("%s: %s; compared the config stored in %s instead (config.yaml is written again)", path, problem, checkpoint)
        return
    _refuse_changes(run_dir, old, str(path), config, allow_change)


def resume_point(run_dir: Path, config: dict[str, Any], allow_change: list[str] = ()) -> Path | None:
    """The checkpoint ``--resume`` goes on from (None: the run stopped before its first checkpoint),
    after the checks of ``check_resume_config``."""
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no such run folder; --resume continues a run there (leave --resume out to start one)")
    folder = run_dir / "checkpoints"
    start_from, stored = None, None
    if folder.exists() and any(folder.glob("*.ckpt")):
        found = newest_resumable(folder)
        if found is None:
            raise CheckpointError(f"{folder}: no checkpoint there loads and resumes training (see the warnings above); start a new run_dir")
        start_from, stored = found[0], found[1]["config"]
    check_resume_config(run_dir, config, allow_change, start_from, stored)
    return start_from


def write_run_config(config_node, path: Path) -> None:
    """``config.yaml`` through a temporary file renamed over it: a killed write leaves the old one whole."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as handle:
            OmegaConf.save(config_node, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def fit(config_node, resume: bool = False, allow_change: list[str] = ()) -> dict[str, Any]:
    """Train one stage; returns the run folder, the best checkpoint and the wall time.

    Raises ``Terminated`` after a SIGTERM or SIGINT (``last.ckpt`` then holds the stop point) and
    ``NonFiniteError`` on a non-finite loss."""
    config = to_dict(config_node)
    run_dir = Path(config["run_dir"])
    folder = run_dir / "checkpoints"
    last = folder / "last.ckpt"
    if not resume and last.exists():
        raise FileExistsError(f"{run_dir}: holds a run already; pass --resume to continue it or choose another run_dir")
    if folder.exists():
        remove_temporary(folder)  # left by a save that was killed
    for stale in run_dir.glob(".config.yaml.tmp-*"):  # left by a config write that was killed
        stale.unlink(missing_ok=True)
    start_from = resume_point(run_dir, config, allow_change) if resume else None
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_config(config_node, run_dir / "config.yaml")
    L.seed_everything(config["seed"], workers=True, verbose=False)
    torch.set_float32_matmul_precision("high")
    data = datamodule(config)
    module = build_module(config, data)
    trainer = build_trainer(config, run_dir)
    start = time.perf_counter()
    stop = SigintAsSigterm()
    try:
        with stop, warnings.catch_warnings():
            # the datamodule keeps the training order's position (ScenarioDataModule.state_dict);
            # Lightning looks for one on the loader only and warns on every mid-epoch resume
            warnings.filterwarnings("ignore", message=r".*your dataloader is not resumable")
            trainer.fit(module, datamodule=data, ckpt_path=str(start_from) if start_from else None, weights_only=True)
    except SIGTERMException:
        guard = next(c for c in trainer.callbacks if isinstance(c, CheckpointOnSigterm))
        where = f"saved {guard.path} at step {trainer.global_step}" if guard.saved else "no checkpoint saved (no step done yet)"
        name, code = ("SIGINT", SIGINT_EXIT) if stop.received else ("SIGTERM", SIGTERM_EXIT)
        raise Terminated(f"{run_dir}: stopped by {name}; {where}; continue with --resume", code) from None
    except SystemExit:
        if stop.forced:  # Lightning turns a KeyboardInterrupt into exit 1
            raise KeyboardInterrupt from None
        raise
    this_start = time.perf_counter() - start
    # the time in training over every start of the run (Timer state in the checkpoints); a run resumed
    # from a checkpoint written before the Timer was kept counts from that checkpoint on
    timer = next(callback for callback in trainer.callbacks if isinstance(callback, Timer))
    seconds = float(timer.time_elapsed("train"))
    best = trainer.checkpoint_callback.best_model_path or str(last)
    if not Path(best).exists() and (folder / "best.ckpt").exists():  # resumed in another folder (a kept unfinished stage)
        best = str(folder / "best.ckpt")
    if not Path(best).exists():
        raise RuntimeError(f"{run_dir}: training ended before the first validation; no checkpoint was written")
    summary = {"run_dir": str(run_dir), "best": best, "last": str(last), "train_seconds": seconds, "epochs": trainer.current_epoch,
               "steps": trainer.global_step, "this_start_seconds": this_start,
               "precision": str(trainer.precision),  # trainer.precision=auto resolved (resolve_precision)
               "device": str(trainer.strategy.root_device), "world_size": trainer.world_size}  # trainer.accelerator=auto resolved
    summary.update(_best_and_stop(trainer, config, best))
    summary["global_rank"] = trainer.global_rank
    if trainer.is_global_zero:
        (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _best_and_stop(trainer: L.Trainer, config: dict[str, Any], best: str) -> dict[str, Any]:
    """The summary's stopping record: the monitored metric, the step of the best checkpoint and its value,
    why training stopped (``stop_reason``) and the early stopping's patience / min_delta and step cap
    (None for a fixed budget)."""
    score = trainer.checkpoint_callback.best_model_score
    early = config["trainer"].get("early_stopping") or {}
    return {"monitor": checkpoint_monitor(config)[0], "best_step": int(read_checkpoint(best).get("global_step", -1)),
            "best_value": None if score is None else float(score), "stopped": stop_reason(trainer),
            "patience": early.get("patience"), "min_delta": float(early.get("min_delta") or 0.0) if early else None,
            "cap": trainer.max_steps if early and trainer.max_steps > 0 else None}


# --------------------------------------------------------------------------- CLI


def _add_training_arguments(parser: argparse.ArgumentParser, default_config: str) -> None:
    parser.add_argument("--config", action="append", default=None, help=f"YAML config(s), merged in order (default {default_config})")
    parser.add_argument("--resume", action="store_true", help="continue the run in run_dir from its last checkpoint")
    parser.add_argument("--allow-change", action="append", default=[], metavar="KEY",
                        help="with --resume: a config key (or group, e.g. trainer) that may differ from the run's config")
    parser.add_argument("overrides", nargs="*",
                        help="key=value overrides, e.g. trainer.max_epochs=3 data.root=data/sumo; trainer.precision= is "
                             "Lightning's training precision (32-true, bf16-mixed, auto), which evaluate and predict "
                             "do not read (their --precision fp32|bf16 is the inference one)")
    parser.set_defaults(_default_config=default_config)


def _run_training(args: argparse.Namespace, stage: str, extra: list[str]) -> int:
    files = args.config or [args._default_config]
    config = load_config(files, list(args.overrides) + extra)
    check_pretrained(config, files)  # before a run folder is made or any data read
    try:
        summary = fit(config, resume=args.resume, allow_change=args.allow_change)
    except Terminated as stop:
        print(f"rmp: {stop}", file=sys.stderr)
        return stop.exit_code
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
