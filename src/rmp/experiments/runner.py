"""``rmp experiment NAME``: run a study's missing runs, one small JSON result per run.

For each run (see ``rmp.experiments.spec``) the runner trains its stages with the training API
(``rmp.training.commands.fit``), evaluates the last state (the end of the cosine schedule; no
checkpoint is picked on validation; a run trained to its plateau, ``budget.plateau`` or
``scratch_plateau``: the best validated state) on the study's split in both minADE conventions (Argoverse: the
ADE of the mode with the best endpoint; nuScenes: the minimum ADE over modes, as the RMP paper),
scores constant velocity on the same split and agents, reads the validation curve from the CSV logs
and writes ``RESULTS/RUN.json`` atomically. A run whose JSON exists is skipped, so a study can be
finished over several sittings; a stage that finished is reused from its run folder, one that was
interrupted is resumed.

Compute is matched: RMP's pretraining + fine-tuning budget (steps x batch, or minutes) is the
scratch baseline's budget; ``scratch_time`` runs get the measured wall-clock of the same-seed RMP
run (pretraining steps cost more than task steps), ``scratch_ft`` runs the fine-tuning budget only. Pretraining
checkpoints are shared between the runs that need the same one, under ``RUNS/pretrain/KEY``, and between
studies: a finished stage of another study (``runs/experiments/*/pretrain/KEY`` or ``*/RUN/STAGE``)
whose config is the same in every key but its folder is used where it lies (``shared_stage``), so
the motion, conditional and occlusion studies pretrain each AutoBot-Joint seed once and train each
motion-task model once.

Data: a study's pretraining reads its ``pretrain_data`` (train and val caches), fine-tuning, scratch and the
evaluation its ``data`` (both with the run's ``network`` and ``benchmark`` put in for ``{network}`` and
``{benchmark}``); ``prepare_data`` checks every root before anything trains and names the command that makes a missing one; a pretraining kept
finished in ``results/NAME/stages`` needs no data (a fresh clone fine-tunes from it without the pool).

Layout: ``results/NAME/`` (committed), ``runs/experiments/NAME/`` (checkpoints, logs: not in git),
``docs/results/NAME.md`` (``--report``). ``--quick`` runs the study at a tiny size into a temporary
folder (or ``--out``), never into ``results/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

from omegaconf import OmegaConf

from rmp.experiments.spec import (DEFAULT_CAP_FACTOR, DEFAULT_PATIENCE, DEFAULT_RECIPE, INIT_LABELS, Plateau, Run, Study, list_studies,
                                 load_study)

log = logging.getLogger(__name__)

CONVENTIONS = ("argoverse", "nuscenes")
# observer views of the evaluation split an ``occluded_subsets`` study needs (at least; more are used)
VIEWS = 8
CURVE_METRIC = "val/min_ade"
# the validation metric a plateau is measured on: the pretraining module's own (the reconstruction
# minADE of the hidden cells), the task stages' minADE (the curves' metric)
PLATEAU_MONITOR = {"pretrain": "val/hidden_min_ade", "finetune": CURVE_METRIC, "scratch": CURVE_METRIC}
# config keys that change how a run is shown or fed, not what it trains: a finished stage is reused
# when only these differ
# keys that change how a run reports or where it runs, not what it learns: a finished stage that
# differs only in these is reused (the device: the same steps on another processor, float rounding apart)
PRESENTATION_KEYS = ("trainer.enable_progress_bar", "trainer.enable_model_summary", "trainer.log_every_n_steps", "data.workers",
                     "data.eval_batch_size", "trainer.logger", "trainer.accelerator")


@dataclass(frozen=True)
class Layout:
    """Where a study writes: result JSONs, run folders (checkpoints, logs), the report."""

    results: Path
    runs: Path
    report: Path

    @classmethod
    def for_study(cls, study: Study, out: Path | None = None) -> "Layout":
        if out is None and not study.quick:
            return cls(Path("results") / study.name, Path("runs") / "experiments" / study.name, Path("docs") / "results")
        if out is None:
            out = Path(tempfile.mkdtemp(prefix=f"rmp-experiment-{study.name}-quick-"))
        layout = cls(out / "results" / study.name, out / "runs" / study.name, out / "report")
        if study.quick and _inside(layout.results, Path("results")):
            raise ValueError(f"--quick results never go into results/ (got --out {out}); choose another folder")
        return layout


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


# --------------------------------------------------------------------------- configs and budgets


def _max_time(minutes: float) -> str:
    seconds = max(int(round(minutes * 60)), 1)
    return f"{seconds // 86400:02d}:{seconds % 86400 // 3600:02d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def validation_schedule(validate_every: int, epoch_batches: int) -> tuple[int, list[str]]:
    """Trainer overrides that validate (and so save ``last.ckpt``) at every global multiple of
    ``validate_every`` steps, whatever the epoch length; returns (batches per epoch, overrides).

    Lightning counts ``val_check_interval`` within an epoch, so each epoch is cut to a multiple of
    the interval (``limit_train_batches``; the shuffled order changes every epoch, so no window is
    left out for good), or, when an epoch is shorter than the interval, to a divisor of it, with a
    validation every so many epochs."""
    if epoch_batches < 1:
        raise ValueError("no full training batch: fewer training windows than data.batch_size")
    if epoch_batches >= validate_every:
        length = epoch_batches - epoch_batches % validate_every
        overrides = [f"trainer.val_check_interval={validate_every}", "trainer.check_val_every_n_epoch=1"]
    else:
        length = max(d for d in range(1, epoch_batches + 1) if validate_every % d == 0)
        overrides = ["trainer.val_check_interval=1.0", f"trainer.check_val_every_n_epoch={validate_every // length}"]
    if length < epoch_batches:
        overrides.append(f"trainer.limit_train_batches={length}")
    return length, overrides


def _budget_overrides(unit: str, amount: float, validate_every: int) -> list[str]:
    if unit == "steps":
        return [f"trainer.max_steps={int(amount)}", "trainer.max_epochs=-1", "trainer.max_time=null"]
    # at least one validation, so a short (or slowed-down) run still leaves a checkpoint
    return [f"trainer.max_time={_max_time(amount)}", "trainer.max_steps=-1", "trainer.max_epochs=-1",
            f"trainer.min_steps={validate_every}"]


def _plateau_overrides(stage: str, plateau: Plateau) -> list[str]:
    """Train until ``PLATEAU_MONITOR[stage]`` stops improving (``trainer.early_stopping``), at most
    ``plateau.max_steps`` steps; the cosine schedule's horizon is that cap."""
    return [f"trainer.max_steps={plateau.max_steps}", "trainer.max_epochs=-1", "trainer.max_time=null",
            f"trainer.early_stopping.monitor={PLATEAU_MONITOR[stage]}", f"trainer.early_stopping.patience={plateau.patience}",
            f"trainer.early_stopping.min_delta={float(plateau.min_delta)}"]


def stage_config(study: Study, run: Run, stage: str, data_root: Path, run_dir: Path, *, pretrained: str | None = None,
                 limit_train: int | None = None, amount: float | None = None, train_windows: int | None = None,
                 unit: str | None = None, plateau: Plateau | None = None):
    """The training config of one stage (``pretrain``, ``finetune`` or ``scratch``) of a run.

    ``amount``: the stage's budget in the study's unit (default: the pretraining or fine-tuning budget,
    or, under ``budget.plateau``, that plateau); ``plateau``: train to this plateau instead of a budget;
    ``train_windows``: the training windows of the data root (read from its cache if not given);
    ``unit``: ``steps`` or ``minutes`` (default: the study's)."""
    from rmp.training.config import load_config

    settings = study.settings(run.model)
    files = [f"sumo/{run.model}/{stage}.yaml", *settings.configs]
    if plateau is None and amount is None:
        plateau = study.budget.plateau
    if plateau is None and amount is None:
        amount = study.budget.pretrain if stage == "pretrain" else study.budget.finetune
    overrides = [
        # progress bars fill log files; the runner logs one line per stage instead
        "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
        *study.overrides, *settings.overrides,
        f"data.root={data_root}", f"seed={run.seed}", f"run_dir={run_dir}",
        *(_plateau_overrides(stage, plateau) if plateau is not None
          else _budget_overrides(unit or study.budget.unit, amount, study.budget.validate_every)),
    ]
    if not run.anchor:  # only when off, so an anchored stage's config is the one earlier studies saved
        overrides.append("model.anchor=false")
    if stage == "pretrain":
        overrides += [f"mask.profile={run.profile}", f"mask.ratio={run.ratio}", f"mask.target_policy={run.target_policy}"]
        if run.pretrain_schedule not in (None, "cosine"):  # only off the default, as ``schedule`` below
            overrides.append(f"optim.schedule={run.pretrain_schedule}")
    else:
        overrides += [f"mask.task={run.task}", f"data.limit_train={limit_train if limit_train is not None else 'null'}"]
        if run.schedule != "cosine":  # only off the default, so a default stage's config is the one saved before
            overrides.append(f"optim.schedule={run.schedule}")
        if run.ema is not None:
            overrides.append(f"optim.ema_decay={run.ema}")
    if stage == "finetune":
        if pretrained is None:
            raise ValueError(f"{run.name}: fine-tuning needs a pretraining checkpoint")
        overrides += [f"finetune.pretrained={pretrained}", f"finetune.init_decoder={str(run.init_decoder).lower()}",
                      f"finetune.freeze_encoder={str(run.freeze_encoder).lower()}"]
        # only off the defaults, so a default run's config is the one earlier studies saved
        if run.encoder_lr != 1.0:
            overrides.append(f"finetune.encoder_lr_scale={run.encoder_lr}")
        if run.encoder_warmup:
            overrides.append(f"finetune.encoder_warmup_steps={run.encoder_warmup}")
    batch_size = int(load_config(files, overrides).data.batch_size)
    windows = train_windows if train_windows is not None else _train_windows(Path(data_root))
    if limit_train is not None and stage != "pretrain":
        windows = min(windows, limit_train)
    _, schedule = validation_schedule(study.budget.validate_every, windows // batch_size)
    return load_config(files, overrides + schedule)


def scratch_amount(study: Study, run: Run, batch_sizes: dict[str, int]) -> float:
    """The scratch baseline's budget in the study's unit: RMP's pretraining + fine-tuning (``scratch``)
    or fine-tuning alone (``scratch_ft``); a steps budget is matched in scenarios seen (steps x batch)."""
    budget = study.budget
    if budget.unit == "minutes":
        return budget.scratch_total if run.init == "scratch" else budget.finetune
    samples = budget.finetune * batch_sizes["finetune"]
    if run.init == "scratch":
        samples += budget.pretrain * batch_sizes["pretrain"]
    steps = samples / batch_sizes["scratch"]
    if steps != int(steps):
        raise ValueError(f"{run.name}: {samples:g} scenarios are not a whole number of scratch batches of {batch_sizes['scratch']}")
    return steps


def plateau_for(study: Study, run: Run, batch_sizes: dict[str, int]) -> Plateau:
    """The plateau a ``scratch_plateau`` run trains to: the study's ``budget.plateau``, else (a steps
    budget) ``DEFAULT_PATIENCE`` validations and a cap of ``DEFAULT_CAP_FACTOR`` x the ``scratch``
    baseline's equal total budget, rounded up to a validation."""
    if study.budget.plateau is not None:
        return study.budget.plateau
    every = study.budget.validate_every
    total = scratch_amount(study, replace(run, init="scratch"), batch_sizes)
    return Plateau(patience=DEFAULT_PATIENCE, max_steps=every * math.ceil(DEFAULT_CAP_FACTOR * total / every))


def _measured_steps(study: Study, run: Run, layout: "Layout", batch_sizes: dict[str, int]) -> tuple[int, str]:
    """(steps, what they match) of a ``scratch`` or ``scratch_ft`` run under a plateau budget: the
    scenarios its RMP pair saw (pretraining + fine-tuning, or fine-tuning only) in scratch batches."""
    pair = study.wall_clock_pair(run)
    path = layout.results / f"{pair.name}.json"
    if not path.exists():
        raise ValueError(f"{run.name}: trains for the steps of {pair.name} (a plateau budget has no fixed one), which has "
                         f"no result yet; run it first (rmp experiment {study.name} --only {pair.name})")
    stages = json.loads(path.read_text())["compute"]["stages"]
    samples = stages["finetune"]["samples"] + (stages["pretrain"]["samples"] if run.init == "scratch" else 0)
    matched = "pretraining + fine-tuning" if run.init == "scratch" else "fine-tuning only"
    return max(round(samples / batch_sizes["scratch"]), 1), matched


def _train_windows(data_root: Path) -> int:
    from rmp.data.cache import ScenarioCache

    return len(ScenarioCache(data_root / "train"))


def _pretrain_windows(root: Path, layout: "Layout") -> int:
    """The training windows of a pretraining root: its cache's count, or, where the cache is not here
    (a fresh clone whose pretrainings are all kept in ``results/STUDY/stages``, ``prepare_data``), the
    count an earlier result of the study recorded for the same root (the stage config's validation
    schedule depends on it, so the kept stage is matched only with the true count)."""
    if (root / "train" / "manifest.json").exists():
        return _train_windows(root)
    for path in sorted(layout.results.glob("*.json")):
        data = json.loads(path.read_text()).get("data", {})
        if data.get("pretrain_root") == str(root) and data.get("pretrain_train_windows"):
            return int(data["pretrain_train_windows"])
    command = data_command(root)
    raise ValueError(f"{root / 'train'}: no cache there for the pretraining and no result of {layout.results} records its window "
                     f"count{f' (make it with `{command}`)' if command else ''}")


def _kept_pretraining(layout: "Layout", run: Run) -> bool:
    """Whether ``run``'s pretraining is kept finished in the study's committed stages."""
    return (layout.results / "stages" / "pretrain" / run.pretrain_key / "train_summary.json").exists()


def limit_for(run: Run, train_windows: int, batch_size: int) -> int | None:
    """``data.limit_train`` for a run's fraction, or its ``windows``, of the training windows (None: all
    of them); a fraction gives at least one batch, since training batches drop the last incomplete one.
    ``data.limit_train`` takes the first N windows, so the sets of one data root are nested (the 200
    inside the 1,000) and the same for every init and seed."""
    if run.windows is not None:
        if run.windows > train_windows:
            raise ValueError(f"{run.name}: windows={run.windows:,}, but the task data's training split holds "
                             f"{train_windows:,} windows; choose windows <= {train_windows:,} or simulate more (--train-windows)")
        if run.windows < batch_size:
            raise ValueError(f"{run.name}: windows={run.windows} is less than one training batch ({batch_size}); "
                             "training batches drop an incomplete one")
        return None if run.windows == train_windows else run.windows
    if run.fraction >= 1.0:
        return None
    return max(int(round(run.fraction * train_windows)), batch_size)


def train_stage(config) -> dict[str, Any]:
    """Train one stage, or reuse the run folder's finished training (resume an interrupted one).
    A folder holding a run of another config is refused rather than mixed in."""
    from rmp.training.commands import fit
    from rmp.training.config import to_dict

    run_dir = Path(config.run_dir)
    wanted = to_dict(config)
    saved = run_dir / "config.yaml"
    last = run_dir / "checkpoints" / "last.ckpt"
    if saved.exists() and last.exists():
        previous = OmegaConf.to_container(OmegaConf.load(saved), resolve=True)
        changed = _training_changes(previous, wanted)
        if changed:
            raise ValueError(f"{run_dir}: holds a run of another config (differs in {changed[:6]}); "
                             "delete that folder (and the result JSONs made from it) to retrain")
    summary_file = run_dir / "train_summary.json"
    if summary_file.exists() and last.exists():
        summary = json.loads(summary_file.read_text())
        summary["reused"] = True
        return summary
    resume = last.exists()
    if resume:
        log.info("resuming %s", run_dir)
    # the folder's config.yaml was checked above; a checkpoint written in another folder (a kept unfinished
    # stage, restored) names that folder and its pretraining's, which a resume reads nothing from
    summary = fit(config, resume=resume, allow_change=("run_dir", "finetune.pretrained"))
    summary["reused"] = False
    summary["resumed"] = resume
    return summary


def _training_changes(previous: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """The keys in which two stage configs differ in what they train (``run_dir`` and presentation aside)."""
    return sorted(k for k in _changed_keys(previous, wanted) if k not in PRESENTATION_KEYS + ("run_dir",))


def shared_stage(config, studies_root: Path) -> dict[str, Any] | None:
    """The same training, finished in another study's folder, or None.

    ``config``: a stage config whose ``run_dir`` is ``STUDIES_ROOT/STUDY/A/B`` (``pretrain/KEY``, or
    ``RUN/STAGE`` for fine-tuning and scratch). Returns that training's summary (``reused``, with
    ``shared_from`` its folder) when the run's own folder holds no training yet and a folder
    ``STUDIES_ROOT/*/A/B`` (or, failing that, any ``*/pretrain/*`` or ``*/*/B``) holds a finished one
    (``train_summary.json`` and ``checkpoints/last.ckpt``)
    whose config differs in nothing but ``run_dir`` and the presentation keys: same data, seed,
    budget, schedule, model, mask and, for fine-tuning, the same pretrained checkpoint. The first
    match in name order wins. So the motion, conditional and occlusion studies pretrain each seed
    once, and a task run the motion study made (a motion model scored on the conditional agents) is
    evaluated, not trained again.
    """
    from rmp.training.config import to_dict

    wanted = to_dict(config)
    own = Path(config.run_dir)
    if (own / "config.yaml").exists() or (own / "checkpoints" / "last.ckpt").exists():
        return None  # the run's own folder decides (reuse, resume or refuse: ``train_stage``)
    # the run's own folder is never a candidate: it holds no config.yaml (checked above). Folders of the
    # same name first, then any stage of the same kind (another study may name the same training
    # otherwise: ``-bench_sumo`` where the data root is spelled out)
    root = Path(studies_root)
    kind = "pretrain/*" if own.parent.name == "pretrain" else f"*/{own.name}"
    candidates = dict.fromkeys([*sorted(root.glob(f"*/{own.parent.name}/{own.name}")), *sorted(root.glob(f"*/{kind}"))])
    for folder in candidates:
        saved, summary_file, last = folder / "config.yaml", folder / "train_summary.json", folder / "checkpoints" / "last.ckpt"
        if not (saved.exists() and summary_file.exists() and last.exists()):
            continue
        previous = OmegaConf.to_container(OmegaConf.load(saved), resolve=True)
        if _training_changes(previous, wanted):
            continue
        summary = json.loads(summary_file.read_text())
        summary.update(reused=True, shared_from=str(folder), last=str(last), run_dir=str(folder))
        if (folder / "checkpoints" / "best.ckpt").exists():
            summary["best"] = str(folder / "checkpoints" / "best.ckpt")
        return summary
    return None


def train_or_share(config, studies_root: Path, kept: Path | None = None) -> dict[str, Any]:
    """``shared_stage`` if another study finished this training, else ``train_stage``. ``kept``: the
    study's committed stages (``results/STUDY/stages``, ``keep_stage``): a finished stage kept there is
    put back into an empty run folder first (a later session, a fresh clone), and a stage that
    finishes here is kept there."""
    relative = Path(*Path(config.run_dir).relative_to(studies_root).parts[1:])  # pretrain/KEY or RUN/STAGE
    if kept is not None:
        restore_stage(kept / relative, Path(config.run_dir))
    summary = shared_stage(config, studies_root)
    if summary is not None:
        log.info("using the finished training %s (same config as %s)", summary["shared_from"], config.run_dir)
        return summary
    summary = train_stage(config)
    if kept is not None:
        keep_stage(Path(config.run_dir), kept / relative)
    return summary


KEPT_FILES = ("config.yaml", "train_summary.json")


def _runs_root(run_dir: Path, kept: Path) -> Path | None:
    """The study's run folder a stage folder lies in: ``run_dir`` without the two parts it shares with
    its kept copy (``pretrain/KEY`` or ``RUN/STAGE``)."""
    parts = run_dir.parts
    return Path(*parts[:-2]) if len(parts) > 2 and parts[-2:] == kept.parts[-2:] else None


def keep_stage(run_dir: Path, kept: Path) -> None:
    """Copy a finished stage into the study's committed folder: its config, its summary, its CSV logs and slim
    copies (``rmp.training.checkpoints.slim_checkpoint``: weights and config, a third of the size) of
    ``last.ckpt`` (and ``best.ckpt`` under a plateau budget, which evaluates it); written whole or not at all. A slim stage serves fine-tuning and
    evaluation, not a resume; nothing is written when the folder holds that stage already."""
    from rmp.training.checkpoints import slim_checkpoint

    if (kept / "train_summary.json").exists() or not (run_dir / "train_summary.json").exists():
        return
    kept.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{kept.name}.", dir=kept.parent))
    try:
        (staging / "checkpoints").mkdir()
        # best.ckpt only where a plateau budget reads it (fine-tuning and evaluation read last.ckpt otherwise)
        plateau = json.loads((run_dir / "train_summary.json").read_text()).get("patience") is not None
        for name in ("last.ckpt", "best.ckpt") if plateau else ("last.ckpt",):
            if (run_dir / "checkpoints" / name).exists():
                slim_checkpoint(run_dir / "checkpoints" / name, staging / "checkpoints" / name)
        for name in KEPT_FILES:
            shutil.copy2(run_dir / name, staging / name)
        if (run_dir / "logs" / "csv").exists():  # the validation curve a result records
            shutil.copytree(run_dir / "logs" / "csv", staging / "logs" / "csv")
        _swap_in(staging, kept)  # where only an unfinished copy (keep_unfinished) is, the finished stage replaces it
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _swap_in(staging: Path, target: Path) -> None:
    """Move the folder ``staging`` to ``target``, replacing a folder there (moved aside first, then deleted)."""
    if not target.exists():
        os.replace(staging, target)
        return
    retired = target.parent / f".{target.name}.retired"
    shutil.rmtree(retired, ignore_errors=True)
    os.replace(target, retired)
    os.replace(staging, target)
    shutil.rmtree(retired, ignore_errors=True)


PARTIAL = "unfinished"  # the folder of a kept stage that holds an unfinished training (``keep_unfinished``)


def keep_unfinished(run_dir: Path, kept: Path) -> int | None:
    """Copy an interrupted stage (``config.yaml`` and a full ``last.ckpt``, no ``train_summary.json``)
    into ``kept/unfinished`` (with ``best.ckpt`` and the CSV logs), whole or not at all, replacing an
    older copy, so a later session resumes it on another machine (``restore_stage``). Full, not slim:
    a resume needs the optimiser and the early-stopping state. Returns the step kept, or None."""
    from rmp.training.checkpoints import read_checkpoint

    last = run_dir / "checkpoints" / "last.ckpt"
    if (run_dir / "train_summary.json").exists() or not (run_dir / "config.yaml").exists() or not last.exists():
        return None
    if (kept / "train_summary.json").exists():
        return None  # finished here already
    step = int(read_checkpoint(last)["global_step"])
    kept.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{PARTIAL}.", dir=kept))
    try:
        (staging / "checkpoints").mkdir()
        for name in ("last.ckpt", "best.ckpt"):
            if (run_dir / "checkpoints" / name).exists():
                shutil.copy2(run_dir / "checkpoints" / name, staging / "checkpoints" / name)
        shutil.copy2(run_dir / "config.yaml", staging / "config.yaml")
        if (run_dir / "logs" / "csv").exists():
            shutil.copytree(run_dir / "logs" / "csv", staging / "logs" / "csv")
        (staging / "kept.json").write_text(json.dumps({"step": step, "run_dir": str(run_dir)}, indent=2))
        _swap_in(staging, kept / PARTIAL)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return step


def keep_unfinished_stages(layout: "Layout") -> list[tuple[str, int]]:
    """``keep_unfinished`` for every stage folder of the study's runs (``pretrain/KEY``, ``RUN/STAGE``):
    (stage, step) of each kept."""
    kept = []
    if not layout.runs.exists():
        return kept
    for folder in sorted(layout.runs.glob("*/*")):
        if folder.is_dir():
            relative = folder.relative_to(layout.runs)
            step = keep_unfinished(folder, layout.results / "stages" / relative)
            if step is not None:
                kept.append((str(relative), step))
    return kept


def _put_back(source: Path, kept: Path, trained_in: Path, run_dir: Path) -> None:
    """Copy a kept stage's checkpoints, config and CSV logs from ``source`` (``kept`` or its unfinished
    copy) into the empty ``run_dir``. A fine-tuning names its pretraining by path: the folder the stage
    was trained in (``trained_in``), moved to this one."""
    config = OmegaConf.load(source / "config.yaml")
    then, now = _runs_root(trained_in, kept), _runs_root(run_dir, kept)
    pretrained = OmegaConf.select(config, "finetune.pretrained")
    if then is not None and now is not None and isinstance(pretrained, str) and pretrained.startswith(str(then)):
        config.finetune.pretrained = str(now) + pretrained[len(str(then)):]
    (run_dir / "checkpoints").mkdir(parents=True)
    for checkpoint in (source / "checkpoints").glob("*.ckpt"):
        shutil.copy2(checkpoint, run_dir / "checkpoints" / checkpoint.name)
    OmegaConf.save(config, run_dir / "config.yaml")
    if (source / "logs" / "csv").exists():
        shutil.copytree(source / "logs" / "csv", run_dir / "logs" / "csv")


def restore_stage(kept: Path, run_dir: Path) -> bool:
    """Put a kept stage (``keep_stage``) back into ``run_dir`` when that folder holds no training yet;
    its summary then points at the restored checkpoints; a kept unfinished stage (``keep_unfinished``)
    is put back without a summary, so ``train_stage`` resumes it. Returns whether it did."""
    partial = kept / PARTIAL
    finished = (kept / "train_summary.json").exists()
    if not (finished or (partial / "config.yaml").exists()) or (run_dir / "config.yaml").exists() or (run_dir / "checkpoints").exists():
        return False
    if not finished:
        _put_back(partial, kept, Path(json.loads((partial / "kept.json").read_text())["run_dir"]), run_dir)
        log.info("restored the unfinished stage %s from %s: it resumes", run_dir, partial)
        return True
    summary = json.loads((kept / "train_summary.json").read_text())
    _put_back(kept, kept, Path(summary["run_dir"]), run_dir)
    summary.update(run_dir=str(run_dir), last=str(run_dir / "checkpoints" / "last.ckpt"), restored_from=str(kept))
    if (run_dir / "checkpoints" / "best.ckpt").exists():
        summary["best"] = str(run_dir / "checkpoints" / "best.ckpt")
    (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    log.info("restored the finished stage %s from %s", run_dir, kept)
    return True


def _changed_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        keys = set(a) | set(b)
        return [k for key in keys for k in _changed_keys(a.get(key), b.get(key), f"{prefix}{key}.")]
    return [] if a == b else [prefix.rstrip(".")]


# --------------------------------------------------------------------------- evaluation


_SELECTIONS: dict[tuple, Any] = {}
_CV_CACHE: dict[tuple, dict[str, float]] = {}


def scored_selection(checkpoint: str, data_root: Path, split: str, scored: str, batch_size: int = 64):
    """[B, N'] the agents of a split a study scores, from a checkpoint's predictions under that mask:
    ``conditional``: the conditional set (the ego, and the samples whose ego is the focal agent, left
    out), for models trained without the ego's future too; ``occluded``: the agents with a future
    occluded at one or more history steps. The set depends on the data, the mask and the model's
    agent rule only (not on its weights), so it is computed once per backbone and data."""
    from rmp.data.loader import ScenarioDataset
    from rmp.training.checkpoints import load_module
    from rmp.evaluation.predictions import collect_predictions

    task = "conditional" if scored == "conditional" else "occlusion"
    module = load_module(checkpoint, {"mask": {"task": task}}).eval()
    config = module.config
    key = (str(Path(data_root).resolve()), split, scored, config["model"]["name"], config["eval"]["agents"],
           config["data"]["max_agents"], config["data"]["max_polylines"], config["mask"]["hide_out_of_view"])
    if key not in _SELECTIONS:
        dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
        out = collect_predictions(module, dataset, batch_size)
        _SELECTIONS[key] = out["agents"] if scored == "conditional" else out["occluded_in_history"] & out["has_future"]
    return _SELECTIONS[key]


def score_on(checkpoint: str, data_root: Path, split: str, convention: str, selection, batch_size: int = 64,
             collected: dict | None = None) -> dict[str, float]:
    """The metrics of a checkpoint, under its own task mask, on a given agent selection [B, N'].
    ``collected``: its predictions under that mask from an earlier pass (else the network runs)."""
    from rmp.data.loader import ScenarioDataset
    from rmp.training.checkpoints import load_module
    from rmp.evaluation.predictions import collect_predictions
    from rmp.evaluation.scoring import score_predictions

    module = load_module(checkpoint, {"eval": {"convention": convention}}).eval()
    config = module.config
    dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    out = collected if collected is not None else collect_predictions(module, dataset, batch_size)
    return score_predictions(out, selection, config, convention)


def focal_agent_figures(config: dict[str, Any], data_root: Path, split: str, predictions: dict) -> dict[str, Any]:
    """A joint model scored on every scored agent, read on the focal agent too: the agents and the
    constant-velocity baseline of the per-agent models (AutoBot-Ego, HiVT), so the rows of a study
    compare on one set. From the predictions already collected (row 0 is the focal agent)."""
    import torch

    from rmp.evaluation.scoring import score_predictions

    focal = torch.zeros_like(predictions["has_future"])
    focal[:, 0] = True
    as_focal = {**config, "eval": {**config["eval"], "agents": "focal"}}
    baseline = constant_velocity_figures(as_focal, data_root, split)
    return {"metrics": {c: score_predictions(predictions, focal, config, c) for c in CONVENTIONS},
            "constant_velocity": {c: baseline[c] for c in CONVENTIONS}}


def constant_velocity_figures(config: dict[str, Any], data_root: Path, split: str, scored: str = "model",
                              selection=None) -> dict[str, Any]:
    """Constant velocity (K = 1) on the split and agents the model is scored on, both conventions.

    For the model's own agent set: ``rmp.baselines.evaluate_constant_velocity``. On a ``selection``
    (conditional or occluded agents): the same predictor on those rows; under occlusion each agent
    keeps the velocity of its last *visible* history cell (the occlusion mask's shown cells)."""
    from rmp.baselines import constant_velocity, evaluate_constant_velocity
    from rmp.data.loader import ScenarioDataset, make_loader
    from rmp.masking import occlusion_mask
    from rmp.metrics import build_metrics
    from rmp.training.modules import scored_agents

    from rmp.models.registry import is_joint

    joint = is_joint(config["model"]["name"])
    agents = scored_agents(config)  # the set the model itself is scored on (HiVT / AutoBot-Ego: focal)
    figures: dict[str, Any] = {"agents": agents if scored == "model" else scored}
    miss = float(config["eval"]["miss_threshold"])
    for convention in CONVENTIONS:
        key = (str(Path(data_root).resolve()), split, agents, scored, convention, joint, config["data"]["max_agents"],
               config["data"]["max_polylines"], None if selection is None else int(selection.sum()))
        if key in _CV_CACHE:
            figures[convention] = _CV_CACHE[key]
            continue
        dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
        metrics = build_metrics(1, convention, joint, miss)
        if selection is None:
            _CV_CACHE[key] = evaluate_constant_velocity(dataset, metrics, agents)
            figures[convention] = _CV_CACHE[key]
            continue
        h, offset = dataset.history_steps, 0
        for batch in make_loader(dataset, 128, shuffle=False):
            size = batch["agent_states"].shape[0]
            chosen = selection[offset : offset + size]  # [b, N']
            offset += size
            rows = chosen.shape[1]
            truth, valid = batch["agent_states"][:, :rows, h:, :2], batch["agent_valid"][:, :rows, h:]
            if scored == "occluded":
                shown = occlusion_mask(batch["history_steps"], batch["visibility"], bool(config["mask"]["hide_out_of_view"]))
                batch = {**batch, "agent_valid": batch["agent_valid"] & shown}
            prediction = constant_velocity(batch, dataset.future_steps, dataset.time_step)[:, :, :rows]  # [b, 1, N', Tf, 2]
            metrics.update(prediction, None, truth, valid, chosen)
        values = {name: float(value) for name, value in metrics.compute().items()}
        values["num_agents"] = int(selection.sum())
        _CV_CACHE[key] = values
        figures[convention] = values
    return figures


def evaluate_run(study: Study, run: Run, checkpoint: str, data_root: Path, config: dict[str, Any],
                 state: str = "last") -> dict[str, Any]:
    """Both conventions: the headline metrics (``metrics``: on the study's scored agents), every
    other set the evaluation gave (``details``) and constant velocity on the same agents.
    ``state``: which checkpoint ``checkpoint`` is (``last``, or ``best`` for a plateau run), recorded
    as ``evaluation.checkpoint``."""
    from rmp.evaluation.evaluate import evaluate_checkpoint

    evaluation = study.evaluation
    task = evaluation.task or run.task
    if evaluation.scored == "occluded_subsets":
        return _occlusion_subsets(checkpoint, data_root, evaluation.split, state)
    if evaluation.scored == "conditional_subsets":
        return _conditional_subsets(checkpoint, data_root, evaluation.split, state)
    selection = None
    if evaluation.scored != "model":
        selection = scored_selection(checkpoint, data_root, evaluation.split, evaluation.scored)
    metrics: dict[str, dict[str, float]] = {}
    details: dict[str, dict[str, Any]] = {}
    # the network runs once: its outputs do not depend on the convention, only the metrics do
    predictions: dict[str, Any] = {}
    for convention in CONVENTIONS:
        result = evaluate_checkpoint(checkpoint, data_root, evaluation.split, task=task, convention=convention,
                                     predictions=predictions, collected=predictions or None)
        extra = {key: value for key, value in result.items() if key.startswith("metrics_")}
        if evaluation.scored == "occluded":
            headline = result["metrics_occluded_agents"]
        elif evaluation.scored == "conditional" and run.task != "conditional":
            # under the run's own mask, which is the mask evaluated above (the study names no task)
            own = predictions if task == run.task else None
            headline = score_on(checkpoint, data_root, evaluation.split, convention, selection, collected=own)
        else:
            headline = result["metrics"]
        if headline is not result["metrics"]:
            extra["metrics_model_agents"] = result["metrics"]
        metrics[convention] = headline
        details[convention] = extra
    agents = result["agents"] if evaluation.scored == "model" else evaluation.scored
    evaluated = {"metrics": metrics, "details": details,
                 "evaluation": {"split": evaluation.split, "task": task, "scored": evaluation.scored, "agents": agents,
                                "scenarios": result["scenarios"], "checkpoint": state},
                 "constant_velocity": constant_velocity_figures(config, data_root, evaluation.split, evaluation.scored, selection)}
    if evaluation.scored == "model" and agents != "focal" and task == "motion":
        evaluated["focal_agent"] = focal_agent_figures(config, data_root, evaluation.split, predictions)
    return evaluated


def _occlusion_subsets(checkpoint: str, data_root: Path, split: str, state: str = "last") -> dict[str, Any]:
    """``evaluate.scored: occluded_subsets``: every observer view of the split under the occlusion mask
    (``rmp.evaluation.occlusion``); the headline metrics are the occluded agents', ``subsets`` holds
    every subset (``subsets.NAME.CONVENTION.METRIC``) and ``constant_velocity`` the reference from the
    shown cells (the stored-velocity one under ``constant_velocity_stored``); ``subsets_full_history``
    the same checkpoint on the same agents given every history cell (the cost of the occlusion)."""
    from rmp.evaluation.occlusion import evaluate_occlusion_views

    figures = evaluate_occlusion_views(checkpoint, data_root, split)
    references = figures["constant_velocity"]
    return {"metrics": figures["subsets"]["occluded"], "subsets": figures["subsets"],
            "evaluation": {"split": split, "task": "occlusion", "scored": "occluded_subsets", "agents": "occluded_subsets",
                           "scenarios": figures["scenarios"], "views": figures["views"], "windows_per_view": figures["windows"],
                           "definitions": figures["definitions"], "checkpoint": state},
            "constant_velocity": {"agents": "shown_cells", **references["shown_cells"]["occluded"]},
            "constant_velocity_stored": {"agents": "stored_velocity", **references["stored_velocity"]["occluded"]},
            "subsets_constant_velocity": references, "subsets_full_history": figures["full_history"]}


def _conditional_subsets(checkpoint: str, data_root: Path, split: str, state: str = "last") -> dict[str, Any]:
    """``evaluate.scored: conditional_subsets``: each run under its own task mask on the conditional set
    and the agents the ego influences (``rmp.evaluation.conditional``); the headline metrics are the
    whole set's, ``subsets`` holds every subset, ``paper`` the RMP paper's figures (every step of
    every agent, the given ego included) of the model and of constant velocity."""
    from rmp.evaluation.conditional import evaluate_conditional_subsets

    figures = evaluate_conditional_subsets(checkpoint, data_root, split)
    references = figures["constant_velocity"]
    # a conditional model also given a plan that says nothing its history does not (the ego at constant
    # velocity): the part of its gain over the motion model that the plan carries
    counterfactual = ({"subsets_counterfactual_plan": evaluate_conditional_subsets(checkpoint, data_root, split,
                                                                                 plan="constant_velocity")["subsets"]}
                      if figures["task"] == "conditional" else {})
    return {"metrics": figures["subsets"]["all"], "subsets": figures["subsets"], **counterfactual,
            "evaluation": {"split": split, "task": figures["task"], "scored": "conditional_subsets", "agents": "conditional_subsets",
                           "scenarios": figures["scenarios"], "followers_known": figures["followers_known"], "followers_rule": figures["followers_rule"],
                           "definitions": figures["definitions"], "checkpoint": state},
            "constant_velocity": {"agents": "shown_cells", **references["shown_cells"]["all"]},
            "subsets_constant_velocity": references,
            "paper": {"rmp_paper": figures["paper"]["model"]}, "paper_constant_velocity": {"rmp_paper": figures["paper"]["shown_cells"]}}


def validation_curve(summary: dict[str, Any], offset_seconds: float = 0.0) -> dict[str, Any]:
    """Validation minADE of a task stage from its CSV logs: ``[step, seconds, value]`` rows, the seconds
    estimated as step x the stage's mean time per step, plus ``offset_seconds`` (the pretraining)."""
    from rmp.plots.curves import read_metric

    rows = read_metric(Path(summary["run_dir"]), CURVE_METRIC)
    per_step = float(summary["train_seconds"]) / max(int(summary["steps"]), 1)
    points = [[int(step), round(offset_seconds + per_step * int(step), 3), float(value)]
              for step, value in zip(rows["step"], rows["value"])]
    return {"metric": CURVE_METRIC, "offset_seconds": offset_seconds, "points": points,
            "seconds": "step x the stage's mean seconds per step (+ the pretraining's seconds for RMP)"}


# --------------------------------------------------------------------------- one run


def _stage_compute(summary: dict[str, Any], config: dict[str, Any], budget: float | None) -> dict[str, Any]:
    """Budget (a plateau stage's: its step cap), steps done, scenarios seen and seconds of one stage;
    ``last_step``: the step of the ``last.ckpt`` the next stage starts from or the evaluation reads (the
    steps done, as validation falls on the final step); ``best_step`` and ``best_value``: the validation
    with the best ``monitor`` value (``best.ckpt``); ``stopped``: ``plateau``, ``cap``, ``budget`` or
    ``time`` (``rmp.training.commands.stop_reason``); ``patience``, ``min_delta``, ``cap``: the early
    stopping's (None for a fixed budget). Summaries written before these were recorded give None."""
    from rmp.training.checkpoints import read_checkpoint

    batch = int(config["data"]["batch_size"])
    early = config["trainer"].get("early_stopping") or {}
    if early:
        budget = config["trainer"]["max_steps"]
    last_step = int(read_checkpoint(summary["last"]).get("global_step", -1))
    if budget_unit(config) == "steps" and last_step != int(summary["steps"]):
        log.warning("%s: last.ckpt holds step %d of %d", summary["run_dir"], last_step, summary["steps"])
    compute = {"budget": budget, "steps": int(summary["steps"]), "last_step": last_step, "batch_size": batch,
               "samples": int(summary["steps"]) * batch, "seconds": float(summary["train_seconds"]),
               "resumed": bool(summary.get("resumed", False)), "reused": bool(summary.get("reused", False)),
               # the seconds count every start of a resumed training (a summary that has this_start_seconds)
               "time_every_start": "this_start_seconds" in summary,
               "monitor": summary.get("monitor"), "best_step": summary.get("best_step"), "best_value": summary.get("best_value"),
               "stopped": summary.get("stopped"), "patience": early.get("patience"),
               "min_delta": float(early.get("min_delta") or 0.0) if early else None, "cap": budget if early else None}
    if "shared_from" in summary:  # another study's training of the same config (``shared_stage``)
        compute["shared_from"] = summary["shared_from"]
    return compute


def budget_unit(config: dict[str, Any]) -> str:
    return "minutes" if config["trainer"].get("max_time") else "steps"


def execute(study: Study, run: Run, data_root: Path, layout: Layout, pretrain_root: Path | None = None) -> dict[str, Any]:
    """Train and evaluate one run; returns its result (not yet written). ``data_root``: the task data
    (fine-tuning, scratch, evaluation); ``pretrain_root``: the pretraining's (default: ``data_root``)."""
    from rmp.training.config import to_dict

    started = time.perf_counter()
    pretrain_root = Path(pretrain_root) if pretrain_root is not None else Path(data_root)
    train_windows = _train_windows(data_root)
    run_root = layout.runs / run.name
    stages: dict[str, dict[str, Any]] = {}
    configs: dict[str, dict[str, Any]] = {}
    budget = study.budget
    # batch sizes of the stages RMP would use, for a budget matched in scenarios seen
    probe = run if run.pretrained else Run(**{**run.fields(), "init": "rmp", **DEFAULT_RECIPE})
    batch_sizes = {stage: int(stage_config(study, probe, stage, data_root, run_root / stage, pretrained="-",
                                           train_windows=train_windows).data.batch_size)
                   for stage in ("pretrain", "finetune", "scratch")}
    limit = limit_for(run, train_windows, batch_sizes["scratch" if not run.pretrained else "finetune"])
    pretrain_windows = _pretrain_windows(pretrain_root, layout) if run.pretrained else None
    if run.pretrained:
        pre_config = stage_config(study, run, "pretrain", pretrain_root, layout.runs / "pretrain" / run.pretrain_key,
                                  train_windows=pretrain_windows)
        log.info("%s: pretraining %s (%s)", run.name, run.pretrain_key, _amount_text(budget.pretrain, budget))
        pre = train_or_share(pre_config, layout.runs.parent, layout.results / "stages")
        stages["pretrain"] = _stage_compute(pre, to_dict(pre_config), budget.pretrain)
        configs["pretrain"] = to_dict(pre_config)
        # a pretraining trained to its plateau hands on its best state, a fixed budget its last
        handed = pre["best"] if budget.plateau is not None else pre["last"]
        task_config = stage_config(study, run, "finetune", data_root, run_root / "finetune", pretrained=handed,
                                   limit_train=limit, train_windows=train_windows)
        log.info("%s: fine-tuning (%s)", run.name, _amount_text(budget.finetune, budget))
        task = train_or_share(task_config, layout.runs.parent, layout.results / "stages")
        stages["finetune"] = _stage_compute(task, to_dict(task_config), budget.finetune)
        configs["finetune"] = to_dict(task_config)
        matched = None
    else:
        unit, plateau = budget.unit, None
        if run.init == "scratch_time":
            unit, amount, matched = "minutes", *_wall_clock_budget(study, run, layout)
        elif run.init == "scratch_plateau":
            plateau = plateau_for(study, run, batch_sizes)
            amount, matched = plateau.max_steps, "own plateau"
        elif budget.plateau is not None:  # no fixed RMP budget to match: the steps its RMP pair took
            amount, matched = _measured_steps(study, run, layout, batch_sizes)
        else:
            amount = scratch_amount(study, run, batch_sizes)
            matched = "pretraining + fine-tuning" if run.init == "scratch" else "fine-tuning only"
        task_config = stage_config(study, run, "scratch", data_root, run_root / "scratch", limit_train=limit, amount=amount,
                                   train_windows=train_windows, unit=unit, plateau=plateau)
        log.info("%s: training from scratch (%s)", run.name,
                 f"{plateau.describe()}" if plateau is not None else f"{amount:g} {unit}")
        task = train_or_share(task_config, layout.runs.parent, layout.results / "stages")
        stages["scratch"] = _stage_compute(task, to_dict(task_config), amount)
        configs["scratch"] = to_dict(task_config)
    train_seconds = sum(stage["seconds"] for stage in stages.values())
    compute = {"unit": unit if not run.pretrained else budget.unit, "stages": stages,
               "total_budget": sum(s["budget"] for s in stages.values()),
               "total_steps": sum(s["steps"] for s in stages.values()), "total_samples": sum(s["samples"] for s in stages.values()),
               "total_seconds": train_seconds, "matched_to": matched,
               "plateau": asdict(budget.plateau) if budget.plateau is not None else None,
               "rule": "scratch = RMP's pretraining + fine-tuning budget (steps x batch, or minutes; under a plateau budget "
                       "the steps x batch the same-seed RMP run took); scratch_time = the measured wall-clock of the same-seed "
                       "RMP run; scratch_ft = the fine-tuning budget only; scratch_plateau = its own plateau"}
    task_config = configs.get("finetune") or configs["scratch"]
    # a stage trained to its plateau is read in its best state, a fixed budget in its last
    state = "best" if task_config["trainer"].get("early_stopping") else "last"
    log.info("%s: evaluating %s", run.name, task[state])
    evaluation = evaluate_run(study, run, task[state], data_root, task_config, state=state)
    pre_seconds = stages.get("pretrain", {}).get("seconds", 0.0)
    result = {
        "study": study.name, "run": run.name, "group": run.group, "label": INIT_LABELS[run.init],
        # windows: the task stage's training windows (data.task_train_windows), for tables grouped by data size
        "fields": {**run.fields(), "windows": limit or train_windows},
        "seed": run.seed,
        "quick": study.quick,
        "data": {"root": str(data_root), "train_windows": train_windows, "task_train_windows": limit or train_windows,
                 # the pretraining's data (None for a run without one)
                 "pretrain_root": str(pretrain_root) if run.pretrained else None, "pretrain_train_windows": pretrain_windows},
        **evaluation,
        "steps": compute["total_steps"], "wall_seconds": train_seconds,
        "compute": compute,
        "curve": validation_curve(task, offset_seconds=pre_seconds),
        "config": configs,
        "code": _code_version(),
        "seconds_with_evaluation": time.perf_counter() - started,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return result


def _amount_text(amount: float | None, budget) -> str:
    """A stage's budget for the log: ``400 steps``, or the plateau it trains to."""
    return budget.plateau.describe() if budget.plateau is not None else f"{amount:g} {budget.unit}"


def _wall_clock_budget(study: Study, run: Run, layout: Layout) -> tuple[float, str]:
    """(minutes, what they match) for a ``scratch_time`` run: the training seconds of its RMP pair."""
    pair = study.wall_clock_pair(run)
    path = layout.results / f"{pair.name}.json"
    if not path.exists():
        raise ValueError(f"{run.name}: trains for the wall-clock of {pair.name}, which has no result yet; run it first "
                         f"(rmp experiment {study.name} --only {pair.name})")
    seconds = float(json.loads(path.read_text())["compute"]["total_seconds"])
    return seconds / 60.0, f"wall-clock of pretraining + fine-tuning ({pair.name})"


def _code_version() -> dict[str, str]:
    import torch

    version = {"torch": torch.__version__}
    try:
        root = Path(__file__).resolve().parents[3]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            version["git"] = commit.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` as JSON atomically (a temporary file in the same folder, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w") as file:
            json.dump(payload, file, indent=1)
            file.write("\n")
        os.chmod(tmp, 0o644)  # mkstemp makes it private; results are for everyone
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------- data


def label_splits(study: Study, runs: list[Run]) -> list[str]:
    """Splits that need occlusion labels: those of every occlusion-trained run, and the evaluation
    split under the occlusion mask."""
    splits: list[str] = []
    if any(r.task == "occlusion" for r in runs):
        splits += ["train", "val"]
    if study.evaluation.task == "occlusion" or any(r.task == "occlusion" for r in runs):
        splits.append(study.evaluation.split)
    return list(dict.fromkeys(splits))


# how to make the data roots the studies name: (path pattern, command); ``{network}`` is the network the
# path names, ``{others}`` every other SUMO network
DATA_COMMANDS = (
    (r"data/sumo", "rmp data sumo data/sumo"),
    (r"data/sumo-interacting", "rmp data sumo data/sumo-interacting --ego interacting"),
    (r"data/sumo_v2", "rmp data sumo data/sumo_v2 --benchmark v2"),
    (r"data/sumo_v2_3s", "rmp data sumo data/sumo_v2_3s --benchmark v2 --future-seconds 3"),
    (r"data/sumo-pool", "rmp data sumo data/sumo-pool --train-windows 100000 --val-windows 3000 --test-windows 100 --seed 7"),
    (r"data/sumo-transfer/without-(?P<network>\w+)", "rmp data sumo data/sumo-transfer/without-{network} --networks {others} "
                                                     "--train-windows 20000 --val-windows 3000 --test-windows 100 --seed 13"),
    (r"data/sumo-transfer/(?P<network>\w+)", "rmp data sumo data/sumo-transfer/{network} --networks {network} "
                                             "--train-windows 3000 --val-windows 1000 --test-windows 3000 --seed 11"),
)


def data_command(root: Path) -> str | None:
    """The command that makes a data root a study names (``DATA_COMMANDS``), or None."""
    from rmp.data.sumo import NETWORKS

    for pattern, command in DATA_COMMANDS:
        match = re.fullmatch(pattern, Path(root).as_posix())
        if match:
            network = match.groupdict().get("network")
            return command.format(network=network, others=",".join(spec.name for spec in NETWORKS if spec.name != network))
    return None


class DataRoots(NamedTuple):
    """The data one run reads: ``task`` (fine-tuning, scratch, evaluation), ``pretrain`` (its pretraining's train and val)."""

    task: Path
    pretrain: Path


def _check_root(root: Path, splits: tuple[str, ...], what: str, option: str) -> None:
    for split in dict.fromkeys(splits):
        if not (root / split / "manifest.json").exists():
            command = data_command(root)
            hint = f" (make it with `{command}`)" if command else ""
            raise ValueError(f"{root / split}: no cache there for {what}{hint}; pass {option} ROOT with {'/'.join(dict.fromkeys(splits))} "
                             "caches")


def _check_windows(runs: list[Run], roots: dict[str, Path]) -> None:
    """Every ``windows`` run against its task data's training split, before anything trains."""
    from rmp.data.cache import ScenarioCache

    counts: dict[Path, int] = {}
    for run in runs:
        if run.windows is None:
            continue
        root = roots[run.name]
        if root not in counts:
            counts[root] = len(ScenarioCache(root / "train"))
        if run.windows > counts[root]:
            command = data_command(root)
            hint = f" (made by `{command}`)" if command else ""
            raise ValueError(f"{run.name}: windows={run.windows:,}, but {root / 'train'} holds {counts[root]:,} training windows{hint}; "
                             f"choose windows <= {counts[root]:,} or simulate a larger training split (--train-windows)")


def _quick_copy(source: Path, target: Path, splits: tuple[str, ...]) -> Path:
    for split in splits:
        if not (target / split / "manifest.json").exists():
            shutil.rmtree(target / split, ignore_errors=True)
            shutil.copytree(source / split, target / split)
    return target


def prepare_data(study: Study, runs: list[Run], data: Path | None, layout: Layout,
                 pretrain_data: Path | None = None) -> dict[str, DataRoots]:
    """Run name -> the data roots it reads, every root checked before anything trains.

    The task data: ``--data``, else the study's ``data`` (full size), else a tiny simulated SUMO
    benchmark (quick). The pretraining's: ``--pretrain-data``, else, for a study with its own
    ``pretrain_data``, that (quick: a copy of the task data's train and val, so that the stages read
    different roots), else the task data. Both with the run's network put in for ``{network}``. A
    missing root is refused with the command that makes it, a ``windows`` larger than its training
    split too. Quick runs label a copy for occlusion; full runs ask for ``rmp label-occlusion``."""
    from rmp.experiments.spec import fill_root

    template = Path(data) if data is not None else (None if study.quick else study.data)
    if template is None:
        template = layout.runs.parent / "data"
        if not (template / "test" / "manifest.json").exists():
            from rmp.data.sumo import NETWORKS, generate_benchmark

            log.info("simulating a tiny SUMO benchmark into %s", template)
            generate_benchmark(template, train_windows=64, val_windows=32, test_windows=32, seed=0, workers=1, progress=False,
                               networks=[spec for spec in NETWORKS if spec.name == "grid"])
    given = {run.name: fill_root(template, run) for run in runs}
    distinct = list(dict.fromkeys(given.values()))
    for root in distinct:
        _check_root(root, ("train", "val", study.evaluation.split), f"the task data of study {study.name}", "--data")
    # the pretraining's own root, where it has one (else it reads the task data, as before the key existed)
    pretraining: dict[str, Path] = {}
    own = pretrain_data is not None or (study.pretrain_data is not None and not study.quick)
    if own:
        pretraining = {run.name: fill_root(pretrain_data, run) if pretrain_data is not None else study.pretrain_root(run)
                       for run in runs if run.pretrained}
        # a root is needed only by a pretraining still to train: a kept one (a fresh clone) is reused without it
        needed = {pretraining[run.name] for run in runs if run.pretrained and not _kept_pretraining(layout, run)}
        for root in dict.fromkeys(pretraining.values()):
            if root in needed or (root / "train" / "manifest.json").exists():
                _check_root(root, ("train", "val"), f"the pretraining data of study {study.name}", "--pretrain-data")
            else:
                _pretrain_windows(root, layout)  # its window count must be on record
    _check_windows(runs, given)
    if not own and study.pretrain_data is not None:  # quick: a copy of the task data, read apart
        pretraining = {run.name: _quick_copy(given[run.name], layout.runs.parent / ("pretrain-data" + (
            f"-{run.network}" if run.network is not None else "")), ("train", "val")) for run in runs if run.pretrained}
    labelled = {root: _labelled(study, runs, root, layout, "data-labelled" if len(distinct) == 1 else f"data-labelled-{index}")
                for index, root in enumerate(distinct)}
    roots = {}
    for run in runs:
        task = labelled[given[run.name]]
        roots[run.name] = DataRoots(task, pretraining.get(run.name, task))
    return roots


def _labelled(study: Study, runs: list[Run], root: Path, layout: Layout, name: str) -> Path:
    """``root``, or (quick) a copy of it under ``name`` with the occlusion labels the runs need."""
    from rmp.data.cache import ScenarioCache

    views = VIEWS if study.evaluation.scored == "occluded_subsets" else 1

    def unlabelled(folder: Path, split: str) -> bool:
        cache = ScenarioCache(folder / split)
        if not cache.has("visibility"):
            return True
        return split == study.evaluation.split and cache.observers < views

    missing = [split for split in label_splits(study, runs) if unlabelled(root, split)]
    if not missing:
        return root
    if not study.quick:
        commands = "; ".join(f"rmp label-occlusion {root / split}" + (f" --observers {views}" if split == study.evaluation.split
                                                                          and views > 1 else "") for split in missing)
        raise ValueError(f"study {study.name} needs occlusion labels in {missing}: run {commands}")
    from rmp.occlusion import label_cache

    labelled = _quick_copy(root, layout.runs.parent / name, tuple(dict.fromkeys(("train", "val", study.evaluation.split))))
    for split in missing:
        if unlabelled(labelled, split):
            log.info("labelling occlusion in %s", labelled / split)
            label_cache(labelled / split, observers=views if split == study.evaluation.split else 1)
    return labelled


# --------------------------------------------------------------------------- the study


def run_study(study: Study, data: Path | None = None, layout: Layout | None = None, only: list[str] | None = None,
              pretrain_data: Path | None = None) -> dict[str, Any]:
    """Run every selected run whose result JSON is missing; returns counts and the layout. ``data``,
    ``pretrain_data``: roots in place of the study's (``prepare_data``)."""
    layout = layout or Layout.for_study(study)
    runs = study.select(only)
    todo = [r for r in runs if not (layout.results / f"{r.name}.json").exists()]
    # a scratch_time run's budget (under a plateau budget a scratch run's too) is measured on its RMP pair: those run first
    todo.sort(key=study.needs_pair)
    log.info("study %s: %d runs selected, %d done, %d to run (results in %s)", study.name, len(runs), len(runs) - len(todo), len(todo),
             layout.results)
    if not todo:
        return {"ran": [], "skipped": [r.name for r in runs], "layout": layout}
    roots = prepare_data(study, todo, data, layout, pretrain_data)
    ran = []
    for index, run in enumerate(todo, 1):
        log.info("[%d/%d] %s", index, len(todo), run.name)
        result = execute(study, run, roots[run.name].task, layout, roots[run.name].pretrain)
        write_json(layout.results / f"{run.name}.json", result)
        ran.append(run.name)
    return {"ran": ran, "skipped": [r.name for r in runs if r not in todo], "layout": layout}


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help=f"a study of configs/experiments ({', '.join(list_studies())}) or a study YAML file")
    parser.add_argument("--quick", action="store_true",
                        help="tiny data, networks and budgets, into a temporary folder (never results/)")
    parser.add_argument("--report", action="store_true", help="only turn the result JSONs into the report (table + figure)")
    parser.add_argument("--data", type=Path, default=None,
                        help="data root with train/val/test caches (default: the study's data; {network} is put in); the "
                             "pretraining reads it too unless the study names its own pretrain_data")
    parser.add_argument("--pretrain-data", type=Path, default=None,
                        help="data root with train/val caches for the pretraining (default: the study's pretrain_data)")
    parser.add_argument("--only", nargs="+", default=None, metavar="RUN",
                        help="run names or groups, shell patterns allowed ('*-rmp-*')")
    parser.add_argument("--out", type=Path, default=None,
                        help="write results/, runs/ and report/ under this folder "
                             "(instead of results/NAME, runs/experiments/NAME, docs/results)")
    parser.add_argument("--list", action="store_true", help="list the study's runs and which are done")
    parser.add_argument("--keep-unfinished", action="store_true",
                        help="copy every interrupted stage (a last.ckpt, not finished) into results/NAME/stages/.../unfinished, "
                             "to commit: a later session on another machine resumes it")


def stage_state(layout: Layout, relative: Path) -> str | None:
    """Where a stage (``pretrain/KEY`` or ``RUN/STAGE`` under the study's run folders) stands: ``done``
    (its ``train_summary.json``, here or committed under ``results/NAME/stages``), ``at step N`` (a
    ``last.ckpt`` to resume from), or None (not started)."""
    local = layout.runs / relative
    if any((folder / "train_summary.json").exists() for folder in (local, layout.results / "stages" / relative)):
        return "done"
    last = local / "checkpoints" / "last.ckpt"
    if not last.exists():
        partial = layout.results / "stages" / relative / PARTIAL / "kept.json"
        return f"at step {json.loads(partial.read_text())['step']} (kept unfinished)" if partial.exists() else None
    from rmp.training.checkpoints import read_checkpoint

    try:
        return f"at step {int(read_checkpoint(last)['global_step'])}"
    except Exception as error:  # a half-written or foreign file: say so, list the rest
        return f"last.ckpt unreadable ({type(error).__name__})"


def list_stages(layout: Layout, run: Run, done: bool) -> str:
    """The ``--list`` detail of a run: its pretraining and how far it is; for a run not done, a task stage
    that has started (so a study spread over sessions shows what a rerun resumes)."""
    parts = [f"pretraining {run.pretrain_key or '-'}"]
    if run.pretrain_key is not None:
        parts[0] += f": {stage_state(layout, Path('pretrain') / run.pretrain_key) or 'not started'}"
    if not done:
        stage = "finetune" if run.pretrained else "scratch"
        state = stage_state(layout, Path(run.name) / stage)
        if state is not None:
            parts.append(f"{stage}: {state}")
    return "; ".join(parts)


def run(args: argparse.Namespace) -> int:
    from rmp.experiments.report import goal_summary, load_results, write_report

    study = load_study(args.name, quick=args.quick)
    layout = Layout.for_study(study, args.out)
    if args.keep_unfinished:
        kept = keep_unfinished_stages(layout)
        for stage, step in kept:
            print(f"kept {stage} at step {step} -> {layout.results / 'stages' / stage / PARTIAL}")
        print(f"{len(kept)} unfinished stage(s) kept; commit {layout.results / 'stages'} so a later session resumes them")
        return 0
    if args.list:
        runs = study.select(args.only)
        for item in runs:
            done = (layout.results / f"{item.name}.json").exists()
            print(f"{'done' if done else 'todo'}  {item.name}  ({list_stages(layout, item, done)})")
        print(f"{sum((layout.results / f'{r.name}.json').exists() for r in runs)}/{len(runs)} done in {layout.results}; "
              f"{study.budget.describe({run.init for run in study.runs})}")
        for line in goal_summary(study, load_results(layout.results, study.name)):
            print(line)
        return 0
    if not args.report:
        outcome = run_study(study, args.data, layout, args.only, args.pretrain_data)
        print(f"study {study.name}: ran {len(outcome['ran'])}, skipped {len(outcome['skipped'])} (results exist) -> {layout.results}")
        if not study.quick:
            print(f"report: rmp experiment {args.name} --report")
            return 0
    markdown, figure = write_report(study, layout.results, layout.report)
    print(f"wrote {markdown}" + (f" and {figure}" if figure else ""))
    return 0
