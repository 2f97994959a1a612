"""Run configuration: YAML files under ``configs/`` (``rmp/configs`` in the package) with command-line overrides (OmegaConf).

A config has the groups ``data``, ``model``, ``mask``, ``loss``, ``optim``, ``trainer``, ``eval``,
``pretrain``, ``finetune`` and the keys ``stage``, ``seed``, ``run_dir``. ``load_config`` starts from
``DEFAULTS``, merges the files in order (``base:`` entries in a file are merged first) and then
``key=value`` overrides such as ``trainer.max_epochs=3 mask.ratio=0.5``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any, Sequence

import yaml
from omegaconf import DictConfig, OmegaConf

# package data (src/rmp/configs; the repository's top-level configs/ links to it): found the same way
# from a source tree, an editable install and a wheel
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

DEFAULTS: dict[str, Any] = {
    "stage": "pretrain",  # pretrain | finetune | scratch
    "seed": 0,
    "run_dir": "runs/default",
    "data": {
        "root": "data/sumo",
        "batch_size": 32,
        "eval_batch_size": 64,
        "max_agents": 16,
        "max_polylines": 128,
        "workers": 2,
        "limit_train": None,
        # which limit_train windows: null / first (the first N, as the cache stores them: whole simulation
        # runs, so a small set sees one network) or spread (a fixed permutation's first N, sorted: nested
        # sets spread over the whole split, the same for every seed)
        "limit_order": None,
    },
    # the rest of a model's keys are its constructor's (configs/*/MODEL/model.yaml; rmp.models)
    "model": {"name": "autobot_joint", "num_modes": 6},
    "mask": {
        "task": "pretrain",  # pretrain | motion | conditional | occlusion
        "profile": "pointwise",  # pointwise | patchwise | time | suffix | long_patch
        "ratio": 0.75,
        "patch_seconds": [0.5, 1.0],
        "target_policy": "all",  # all | hidden
        "always_show_ego": False,
        "hide_out_of_view": True,
    },
    # the rest of the loss keys are its constructor's (rmp.losses; AutoBots' defaults there)
    "loss": {"name": "autobot"},
    "optim": {
        "lr": 7.5e-4,
        "adam_eps": 1e-4,
        "weight_decay": 0.0,
        "grad_clip": 5.0,
        # cosine (warm-up, then decay over the step or time budget) | multistep | constant | plateau
        # (warm-up, then constant until validation stops improving: see plateau_patience)
        "schedule": "cosine",
        "warmup_steps": 100,
        "min_lr_ratio": 0.01,  # the cosine ends at lr * min_lr_ratio; the plateau schedule goes no lower
        # plateau schedule: the learning rate is multiplied by plateau_factor (null: 0.5) after each
        # plateau_patience (null: 3) validations without improvement of the best-checkpoint metric
        "plateau_factor": None,
        "plateau_patience": None,
        # an exponential moving average of the weights (Lightning's EMAWeightAveraging), e.g. 0.999:
        # validation, the best-checkpoint metric and early stopping read the average, and every
        # checkpoint's state_dict holds it (the live weights ride along for --resume); null: off
        "ema_decay": None,
        "milestones": [5, 10, 15, 20],  # multistep: epochs at which the learning rate halves (AutoBots' schedule)
        "gamma": 0.5,
    },
    "trainer": {
        "max_epochs": 20,
        "max_time": None,  # "DD:HH:MM:SS" wall-clock budget
        "precision": "32-true",  # the AutoBot configs set auto (resolve_precision); evaluation runs in fp32
        "accelerator": "auto",  # the GPU where PyTorch sees one, else the CPU (resolve_accelerator)
        "logger": "tensorboard",  # tensorboard | wandb | none: the experiment tracker; CSV logs are always written
        "devices": 1,
        "num_nodes": 1,
        "strategy": "auto",
        "limit_train_batches": None,
        "limit_val_batches": None,
        "log_every_n_steps": 20,
        "enable_progress_bar": True,
        "val_check_interval": None,
        # stop when the validation metric stops improving (Lightning's EarlyStopping): {monitor (null: the
        # stage's checkpoint metric), patience (validations), min_delta}; the best checkpoint then follows
        # the same monitor. null: train for the budget
        "early_stopping": None,
    },
    "eval": {
        "convention": "argoverse",  # argoverse | nuscenes | nuscenes_keyframes (rmp.metrics.CONVENTIONS)
        "agents": "scored",  # focal | scored | all
        "miss_threshold": 2.0,
    },
    "pretrain": {
        "decode_rows": None,  # AutoBot-Ego: rows decoded per scene in a training step (None: every row)
    },
    "finetune": {
        "pretrained": None,  # a pretraining checkpoint
        "init_decoder": False,  # True: start the task decoder from the pretraining decoder
        "freeze_encoder": False,
        # the fine-tuning recipe of a pretrained start: the encoder's (and map encoder's) learning rate
        # is optim.lr x encoder_lr_scale, and 0 for the first encoder_warmup_steps steps (the fresh
        # decoder warms up on a fixed encoder, then both train)
        "encoder_lr_scale": 1.0,
        "encoder_warmup_steps": 0,
    },
}


def load_config(files: Sequence[str | Path] = (), overrides: Sequence[str] = ()) -> DictConfig:
    """DEFAULTS <- each file (and its ``base`` chain) <- ``key=value`` overrides."""
    merged = OmegaConf.create(DEFAULTS)
    for file in files:
        merged = OmegaConf.merge(merged, _read(Path(file)))
    bad = [item for item in overrides if "=" not in item]
    if bad:
        raise ValueError(f"overrides must look like key=value, got {bad}")
    try:
        given = OmegaConf.from_dotlist(list(overrides))
    except yaml.YAMLError:
        for item in overrides:  # name the one that fails
            try:
                OmegaConf.from_dotlist([item])
            except yaml.YAMLError as error:
                raise ValueError(f"override {item!r}: the value is not valid YAML ({_yaml_problem(error)})") from None
        raise
    _check_override_types(merged, given)
    merged = OmegaConf.merge(merged, given)
    _check(merged)
    return merged


def _yaml_problem(error: yaml.YAMLError) -> str:
    mark = getattr(error, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{getattr(error, 'problem', None) or error}{where}"


# keys whose number may be replaced by text (Lightning takes devices=auto)
TEXT_ALLOWED = {"trainer.devices"}


def _check_override_types(base: DictConfig, given: DictConfig, prefix: str = "") -> None:
    """An override may not turn a number or true/false into something else (``model.hidden_dim=abc``
    would fail deep inside a constructor), nor a group of keys into a value (``data=5``)."""
    for key, value in given.items():
        name = f"{prefix}{key}"
        old = base.get(key) if isinstance(base, DictConfig) else None
        if isinstance(old, DictConfig) and not isinstance(value, DictConfig):
            raise ValueError(f"{name} is a group of keys ({name}.KEY=VALUE), got {name}={value!r}")
        if isinstance(value, DictConfig):
            _check_override_types(old if isinstance(old, DictConfig) else OmegaConf.create({}), value, f"{name}.")
        elif name not in TEXT_ALLOWED and value is not None:
            if isinstance(old, bool) and not isinstance(value, bool):
                raise ValueError(f"{name} must be true or false, got {value!r}")
            if isinstance(old, (int, float)) and not isinstance(old, bool) and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise ValueError(f"{name} must be a number, got {value!r}")


def _read(path: Path, seen: tuple[Path, ...] = ()) -> DictConfig:
    if not path.exists():
        candidate = CONFIG_DIR / path
        if candidate.exists():
            path = candidate
        else:
            raise FileNotFoundError(f"config {path} not found (nor under {CONFIG_DIR})")
    if path in seen:
        raise ValueError(f"config {path}: circular 'base' chain {seen}")
    try:
        node = OmegaConf.load(path)
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML ({_yaml_problem(error)})") from None
    if not isinstance(node, DictConfig):
        raise ValueError(f"{path}: holds a list, not a mapping of config groups (data:, model:, ...)")
    bases = node.pop("base", None) or []
    if isinstance(bases, str):
        bases = [bases]
    result = OmegaConf.create({})
    for base in bases:
        result = OmegaConf.merge(result, _read((path.parent / base).resolve(), seen + (path,)))
    return OmegaConf.merge(result, node)


def _check(config: DictConfig) -> None:
    unknown = set(config.keys()) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    for group, values in DEFAULTS.items():
        if isinstance(values, dict) and not isinstance(config[group], DictConfig):
            raise ValueError(f"'{group}' must be a group of keys, got {config[group]!r}")
        # model, loss and trainer keys go to constructors: they are checked against those below
        if isinstance(values, dict) and group not in ("model", "loss", "trainer"):
            extra = set(config[group].keys()) - set(values)
            if extra:
                raise ValueError(f"unknown keys in '{group}': {sorted(extra)}; known: {sorted(values)}")
    _check_constructor_keys(config)
    max_time = config.trainer.get("max_time")
    if max_time is not None and not (isinstance(max_time, str) and re.fullmatch(r"\d+:\d\d:\d\d:\d\d", max_time.strip())):
        raise ValueError(f"trainer.max_time must be DD:HH:MM:SS (e.g. 00:01:30:00 for 90 minutes) or null, got {max_time!r}")
    _check_early_stopping(config.trainer.get("early_stopping"))
    if config.stage not in ("pretrain", "finetune", "scratch"):
        raise ValueError(f"stage must be pretrain, finetune or scratch, got {config.stage!r}")
    if config.stage == "pretrain" and config.mask.task != "pretrain":
        raise ValueError("a pretraining run needs mask.task=pretrain")
    if config.stage != "pretrain" and config.mask.task == "pretrain":
        raise ValueError(f"a {config.stage} run needs a task mask (mask.task=motion|conditional|occlusion)")
    tune = config.finetune
    scale, hold = tune.get("encoder_lr_scale", 1.0), tune.get("encoder_warmup_steps", 0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"finetune.encoder_lr_scale must be a number > 0 (1: the task's learning rate), got {scale!r}")
    if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
        raise ValueError(f"finetune.encoder_warmup_steps must be a whole number >= 0, got {hold!r}")
    if hold and config.optim.get("schedule", "cosine") == "multistep":
        raise ValueError("finetune.encoder_warmup_steps counts steps; optim.schedule=multistep steps per epoch: use cosine or constant")
    _check_schedule(config.optim)
    rows = config.pretrain.decode_rows
    if rows is not None:
        if isinstance(rows, bool) or not isinstance(rows, int) or rows < 1:
            raise ValueError(f"pretrain.decode_rows must be a whole number >= 1 or null (every row), got {rows!r}")
        if config.model.get("name") != "autobot_ego":
            raise ValueError(
                f"pretrain.decode_rows is for autobot_ego (each row decoded as its own ego); {config.model.get('name')} decodes every agent jointly"
            )


EARLY_STOPPING_KEYS = ("monitor", "patience", "min_delta")


SCHEDULES = ("cosine", "multistep", "constant", "plateau")


def _check_schedule(optim) -> None:
    schedule = optim.get("schedule", "cosine")
    if schedule not in SCHEDULES:
        raise ValueError(f"optim.schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
    factor, patience = optim.get("plateau_factor"), optim.get("plateau_patience")
    if factor is not None and (isinstance(factor, bool) or not isinstance(factor, (int, float)) or not 0 < factor < 1):
        raise ValueError(f"optim.plateau_factor must be a number in (0, 1) or null (0.5), got {factor!r}")
    if patience is not None and (isinstance(patience, bool) or not isinstance(patience, int) or patience < 1):
        raise ValueError(f"optim.plateau_patience must be a whole number >= 1 or null (3), got {patience!r}")
    if schedule != "plateau" and (factor is not None or patience is not None):
        raise ValueError(f"optim.plateau_factor / plateau_patience are for optim.schedule=plateau, not {schedule!r}")
    decay = optim.get("ema_decay")
    if decay is not None and (isinstance(decay, bool) or not isinstance(decay, (int, float)) or not 0 < decay < 1):
        raise ValueError(f"optim.ema_decay must be a number in (0, 1) (e.g. 0.999) or null (no averaging), got {decay!r}")


def _check_early_stopping(early: Any) -> None:
    """``trainer.early_stopping``: null, or {monitor (a logged metric, or null), patience (validations
    without an improvement, >= 1), min_delta (the smallest improvement that counts, >= 0)}."""
    if early is None:
        return
    if not isinstance(early, DictConfig):
        raise ValueError(f"trainer.early_stopping must be null or a group {{monitor, patience, min_delta}}, got {early!r}")
    extra = set(early.keys()) - set(EARLY_STOPPING_KEYS)
    if extra:
        raise ValueError(f"unknown keys in 'trainer.early_stopping': {sorted(extra)}; known: {list(EARLY_STOPPING_KEYS)}")
    patience = early.get("patience")
    if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
        raise ValueError(f"trainer.early_stopping.patience must be a whole number of validations >= 1, got {patience!r}")
    min_delta = early.get("min_delta", 0.0)
    if isinstance(min_delta, bool) or not isinstance(min_delta, (int, float)) or min_delta < 0:
        raise ValueError(f"trainer.early_stopping.min_delta must be a number >= 0, got {min_delta!r}")
    monitor = early.get("monitor")
    if monitor is not None and not (isinstance(monitor, str) and monitor.startswith("val/")):
        raise ValueError(f"trainer.early_stopping.monitor must be a validation metric (val/...) or null, got {monitor!r}")


def _check_constructor_keys(config: DictConfig) -> None:
    """``model.*`` against the registered model's constructor, ``loss.*`` against the named loss's,
    ``trainer.*`` against Lightning's ``Trainer``: a misspelt key fails here, before any set-up."""
    import inspect

    import lightning as L

    from rmp.losses import LOSSES, loss_options
    from rmp.models.registry import MODELS, model_options

    name = config.model.get("name")
    if name not in MODELS:
        raise ValueError(f"unknown model.name {name!r}; registered: {sorted(MODELS)}")
    allowed = model_options(name) | {"name"}
    extra = set(config.model.keys()) - allowed
    if extra:
        raise ValueError(f"unknown keys in 'model' for {name}: {sorted(extra)}; known: {sorted(allowed)}")
    loss = config.loss.get("name", "autobot")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss.name {loss!r}; registered: {sorted(LOSSES)}")
    allowed = loss_options(loss) | {"name"}
    extra = set(config.loss.keys()) - allowed
    if extra:
        raise ValueError(f"unknown keys in 'loss' for {loss}: {sorted(extra)}; known: {sorted(allowed)}")
    allowed = set(inspect.signature(L.Trainer.__init__).parameters) - {"self"}
    extra = set(config.trainer.keys()) - allowed - set(DEFAULTS["trainer"])
    if extra:
        raise ValueError(f"unknown keys in 'trainer': {sorted(extra)}; see lightning.Trainer for the valid ones")
    for key, why in RMP_TRAINER_KEYS.items():
        if key in config.trainer:
            raise ValueError(f"trainer.{key} is not a config key: {why}")
    logger_choice(config.trainer.get("logger"))


# Trainer arguments rmp sets itself, which a config cannot replace (the other trainer keys reach
# Lightning as given: rmp.training.commands.build_trainer)
RMP_TRAINER_KEYS = {
    "callbacks": "rmp adds its own (checkpoints, the max_time timer, the fault guards)",
    "plugins": "rmp adds its own (the checkpoint writer)",
    "enable_checkpointing": "a run is its checkpoints (RUN/checkpoints/best.ckpt and last.ckpt)",
    "default_root_dir": "set run_dir, the run folder",
}

def quiet_lightning() -> None:
    """Lightning's info lines off: the device report ("GPU available: False, used: False", TPU, HPU),
    its "💡 Tip" adverts (litlogger, litmodels) and the like, through the level of the logger they
    go to; its warnings and the model summary stay. ``rmp -v`` (the root logger at DEBUG) keeps them."""
    if logging.getLogger().isEnabledFor(logging.DEBUG):
        return
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).setLevel(logging.WARNING)


LOGGERS = ("tensorboard", "wandb", "none")


def logger_choice(value: Any) -> str:
    """``trainer.logger``: ``tensorboard`` (the default, also for ``true``), ``wandb`` or ``none`` (also
    ``false`` or null, Lightning's words for no logger)."""
    if value is None or value is False:
        return "none"
    if value is True:
        return "tensorboard"
    if value not in LOGGERS:
        raise ValueError(f"trainer.logger must be one of {', '.join(LOGGERS)}, got {value!r}")
    return value


def _no_cuda(asked: str, instead: str) -> str:
    import torch

    why = ("this PyTorch is a CPU-only build" if torch.version.cuda is None
           else f"PyTorch (built for CUDA {torch.version.cuda}) sees no GPU: check the driver (nvidia-smi) and CUDA_VISIBLE_DEVICES")
    return f"{asked}: no CUDA device here ({why}); {instead}"


def resolve_accelerator(accelerator: Any) -> str:
    """``trainer.accelerator``: ``"auto"`` -> ``"cuda"`` where PyTorch sees a CUDA device, else ``"cpu"``
    (not Lightning's own ``auto``, which also takes Apple's MPS, where the float64 scene frames cannot
    go); ``"cuda"`` or ``"gpu"`` without a GPU -> ``ValueError``; any other value as it is."""
    import torch

    name = str(accelerator or "auto").lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    mps = getattr(torch.backends, "mps", None)
    has_gpu = torch.cuda.is_available() or (name == "gpu" and mps is not None and mps.is_available())
    if name in ("cuda", "gpu") and not has_gpu:
        raise ValueError(_no_cuda(f"trainer.accelerator={accelerator}", "use trainer.accelerator=auto (the CPU here) or cpu"))
    return accelerator


def resolve_device(device: str = "auto", option: str = "--device") -> "torch.device":
    """An inference device (``rmp evaluate / predict / export --device``): ``auto`` (the first CUDA
    device where PyTorch sees one, else the CPU), ``cpu``, ``cuda`` (= ``cuda:0``) or ``cuda:N``; a
    ``ValueError`` for CUDA asked for and absent, or N beyond the devices there."""
    import torch

    name = str(device).strip().lower()
    if name == "auto":
        return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    match = re.fullmatch(r"cuda(?::(\d+))?", name)
    if match is None:
        raise ValueError(f"{option} must be auto, cpu, cuda or cuda:N, got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(_no_cuda(f"{option} {device}", f"use {option} cpu (or auto)"))
    index, count = int(match.group(1) or 0), torch.cuda.device_count()
    if index >= count:
        raise ValueError(f"{option} {device}: this machine has {count} CUDA device{'s' if count > 1 else ''} "
                         f"(cuda:0{f' to cuda:{count - 1}' if count > 1 else ''})")
    return torch.device("cuda", index)


def device_argument(text: str) -> str:
    """``--device``'s type: auto, cpu, cuda or cuda:N (whether the device is there is checked when
    the command runs: ``inference_device``)."""
    import argparse

    name = text.strip().lower()
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", name):
        raise argparse.ArgumentTypeError(f"expected auto, cpu, cuda or cuda:N, got {text!r}")
    return name


def add_device_argument(parser, default: str = "auto", what: str = "where the network runs") -> None:
    parser.add_argument("--device", type=device_argument, default=default, metavar="auto|cpu|cuda|cuda:N",
                        help=f"{what} (default %(default)s; auto: the first CUDA GPU where PyTorch sees one, else the CPU)")


def inference_device(args) -> "torch.device":
    """``args.device`` resolved (``resolve_device``); CUDA asked for where there is none is a usage error (exit 2)."""
    from rmp.cli import UsageError

    try:
        return resolve_device(args.device)
    except ValueError as error:
        raise UsageError(str(error)) from None


def native_bf16(accelerator: str = "cpu") -> bool:
    """Whether bf16 matrix products run on hardware units here: a CUDA device with native bf16
    (compute capability 8.0 and later: A100, H100, RTX 30xx on), or a CPU with AMX tiles (Intel
    Sapphire Rapids and later). Elsewhere (older GPUs such as V100 and T4; AVX2 CPUs: AMD Zen 3, older
    Intel) bf16 is emulated, and a bf16-mixed training step of the AutoBots on an AVX2 CPU is several
    times slower than fp32 (benchmarks/autobot_speed.py)."""
    import torch

    if accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            return False
        try:  # PyTorch 2.3 on counts emulated bf16 as supported unless told not to
            return bool(torch.cuda.is_bf16_supported(including_emulation=False))
        except TypeError:
            return bool(torch.cuda.is_bf16_supported())
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None)  # private; absent from older PyTorch releases
    return bool(amx()) if amx is not None else False


def resolve_precision(precision: Any, accelerator: str = "auto") -> Any:
    """``trainer.precision``: ``"auto"`` -> ``"bf16-mixed"`` where bf16 matrix products are native
    (``native_bf16``: a GPU from the A100 on, an AMX CPU), else ``"32-true"``, a GPU without native bf16
    (V100, T4) included: ``16-mixed`` would need loss scaling, so it is left to ``trainer.precision=16-mixed``;
    any other value as it is. The SUMO AutoBot configs use ``auto`` (docs/devices.md)."""
    if precision != "auto":
        return precision
    return "bf16-mixed" if native_bf16(accelerator) else "32-true"


def to_dict(config: DictConfig) -> dict[str, Any]:
    return OmegaConf.to_container(config, resolve=True)  # type: ignore[return-value]


def check_pretrained(config: DictConfig | dict[str, Any], files: Sequence[str | Path] = ()) -> None:
    """A fine-tuning config's ``finetune.pretrained`` must name a file: else a ``FileNotFoundError``
    naming it and the command that makes it, from the pretraining config beside each fine-tuning
    one in ``files`` (``sumo/autobot_ego/finetune.yaml`` -> ``sumo/autobot_ego/pretrain.yaml``)."""
    pretrained = config["finetune"]["pretrained"]
    if config["stage"] != "finetune" or not pretrained or Path(pretrained).is_file():
        return
    beside = [Path(f).with_name("pretrain.yaml") if Path(f).name == "finetune.yaml" else Path(f) for f in files]
    if any(Path(f).name == "finetune.yaml" for f in files) and all(p.exists() or (CONFIG_DIR / p).exists() for p in beside):
        command = "rmp pretrain " + " ".join(f"--config {p}" for p in beside)
    else:
        command = "rmp pretrain --config DATASET/MODEL/pretrain.yaml"
    raise FileNotFoundError(f"{pretrained}: no such pretraining checkpoint (finetune.pretrained); make it with `{command}` "
                            "(with the same data and model overrides), or set finetune.pretrained=PATH to one")


# --------------------------------------------------------------------------- rmp config show


def show_add_arguments(parser) -> None:
    parser.add_argument("--config", action="append", default=[], metavar="FILE",
                        help=f"YAML config, a path or a name under {CONFIG_DIR.name}/ (e.g. sumo/autobot_ego/scratch.yaml); "
                             "repeat to merge in order (none: the code defaults)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="overrides, e.g. trainer.max_epochs=3 data.root=data/sumo")


def show_run(args) -> int:
    """Print the config ``load_config`` builds (defaults, the files, the overrides), checked, as YAML."""
    print(OmegaConf.to_yaml(load_config(args.config, args.overrides)), end="")
    return 0
