"""Study specs: ``configs/experiments/NAME.yaml`` expanded into a list of runs.

A study names its data, its seeds, a training budget per stage, per-backbone configs and a few grids
of *axes*; every grid is expanded (Cartesian product) into runs, and every run is one row of
results. The axes:

==============  =====================================================================================
axis            meaning
==============  =====================================================================================
model           backbone: ``configs/sumo/MODEL/{pretrain,finetune,scratch}.yaml``
init            ``rmp`` (pretrain, then fine-tune), ``scratch`` (the pretraining + fine-tuning budget in
                steps x batch), ``scratch_time`` (the measured wall-clock of the same-seed RMP run:
                pretraining steps cost more than task steps), ``scratch_ft`` (the fine-tuning budget
                only: equal fine-tuning compute, labelled so), ``scratch_plateau`` (trained to its
                own plateau of validation minADE: the study's ``budget.plateau``, or a default one)
task            the training task mask: motion | conditional | occlusion
seed            one seed for every stage of the run (the study's ``seeds`` unless a grid sets it)
profile, ratio  the pretraining mask (pointwise | patchwise | time, share hidden)
target_policy   the pretraining loss: on ``all`` cells or the ``hidden`` ones only
init_decoder    fine-tuning starts from the pretrained decoder too (else a fresh task decoder)
freeze_encoder  fine-tuning keeps the pretrained encoder fixed
encoder_lr      fine-tuning trains the pretrained encoder (and map encoder) at the task's learning rate x
                this (``finetune.encoder_lr_scale``; default 1)
encoder_warmup  fine-tuning holds the pretrained encoder's learning rate at 0 for this many steps while the
                fresh decoder warms up (``finetune.encoder_warmup_steps``; default 0)
pretrain_schedule
                the pretraining's learning-rate schedule, as ``schedule`` is the task stage's: ``cosine`` (the
                default) or ``plateau`` (halved after every 3 validations without improvement, so a
                pretraining stopped on its plateau has annealed first); its own pretraining (``-lrplateau``
                in the pretraining's folder name)
fraction        share of the training windows the task stage (fine-tuning or scratch) sees
windows         the number of training windows the task stage sees (200, 1000, ...; in place of ``fraction``:
                a run sets one or the other); the first N of the task data's training split
                (``data.limit_train``), so the smaller sets lie inside the larger and every init of a seed
                sees the same windows
network         a name put in for ``{network}`` in the study's ``data`` and ``pretrain_data`` (e.g. the held-out
                SUMO network of a transfer study)
benchmark       a name put in for ``{benchmark}`` in the data roots: the benchmark (version) a run reads, e.g.
                ``sumo`` and ``sumo_v2`` for ``data/{benchmark}`` (a study that compares benchmark versions)
anchor          AutoBot's output head: offsets from each cell's anchor (``true``, the default) or the
                published AutoBots head, scene-frame positions directly (``false``: ``model.anchor``);
                every stage of the run, the pretraining included
schedule        the task stage's learning-rate schedule (fine-tuning or scratch; the pretraining keeps its
                own): ``cosine`` (the default: decay over the budget, or over the plateau's cap) or
                ``plateau`` (``optim.schedule=plateau``: halved after every 3 validations without
                improvement, so a run stopped on its plateau has annealed first)
ema             the task stage's moving average of the weights (``optim.ema_decay``, e.g. 0.995: validation,
                early stopping and the checkpoints read the average); null (the default): none
==============  =====================================================================================

The pretraining axes (``profile`` ... ``pretrain_schedule``: the pretraining and the recipe that fine-tunes it) mean nothing for a scratch run and are
``None`` there. Runs that need the same pretraining (model, profile, ratio, target policy, seed and
network and benchmark: the pretraining data; the pretraining's schedule) share one checkpoint (``Run.pretrain_key``).

The pretraining reads the study's ``pretrain_data`` (train and val caches; default: its ``data``),
fine-tuning, scratch and the evaluation read ``data``.
"""

from __future__ import annotations

import fnmatch
import itertools
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from rmp.training.config import CONFIG_DIR

STUDY_DIR = CONFIG_DIR / "experiments"
INITS = ("rmp", "scratch", "scratch_time", "scratch_ft", "scratch_plateau")
TASKS = ("motion", "conditional", "occlusion")
PROFILES = ("pointwise", "patchwise", "time", "suffix", "long_patch")
PRETRAIN_AXES = ("profile", "ratio", "target_policy", "init_decoder", "freeze_encoder", "encoder_lr", "encoder_warmup",
                 "pretrain_schedule")
AXES = ("model", "init", "task", "seed") + PRETRAIN_AXES + ("fraction", "anchor", "windows", "network", "benchmark", "schedule",
                                                             "ema")
SCHEDULES = ("cosine", "plateau")
NETWORK_NAME = re.compile(r"[A-Za-z0-9_]+")
# the axes a data root template may name, ``{network}`` and ``{benchmark}``
PLACEHOLDERS = ("network", "benchmark")
# what each evaluation scores: the model's own agent set, the conditional set (ego and samples
# whose ego is the focal agent left out, for every run), or the agents occluded at a history step
# ``occluded_subsets``: the occluded agents of every observer view of the split, and the hard subsets
# of them (``rmp.evaluation.occlusion``)
# ``conditional_subsets``: the conditional set and the agents the ego influences (``rmp.evaluation.conditional``)
SCORED = ("model", "conditional", "occluded", "occluded_subsets", "conditional_subsets")
UNITS = ("steps", "minutes")
MODEL_LABELS = {"autobot_ego": "AutoBot-Ego", "autobot_joint": "AutoBot-Joint", "hivt64": "HiVT-64", "hivt128": "HiVT-128"}
INIT_LABELS = {"rmp": "RMP + fine-tune", "scratch": "scratch (equal total budget)", "scratch_time": "scratch (equal wall-clock)",
               "scratch_ft": "scratch (fine-tuning budget only)", "scratch_plateau": "scratch (own plateau)"}
# a ``scratch_plateau`` run of a study with a steps budget: this patience (validations), and a cap of
# this many times the scratch baseline's equal total budget
DEFAULT_PATIENCE = 5
DEFAULT_CAP_FACTOR = 4


@dataclass(frozen=True)
class Run:
    """One row of a study: a training recipe and a seed."""

    model: str
    init: str
    task: str
    seed: int
    profile: str | None
    ratio: float | None
    target_policy: str | None
    init_decoder: bool | None
    freeze_encoder: bool | None
    fraction: float | None  # None: the run sets ``windows`` instead
    anchor: bool = True
    windows: int | None = None
    network: str | None = None
    benchmark: str | None = None
    encoder_lr: float | None = None  # the fine-tuning recipe of an RMP run (1.0 and 0 there); None for scratch
    encoder_warmup: int | None = None
    schedule: str = "cosine"  # the task stage's learning-rate schedule
    pretrain_schedule: str | None = None  # the pretraining's ("cosine" for an RMP run); None for scratch
    ema: float | None = None  # the task stage's weight average (optim.ema_decay); None: none

    @property
    def pretrained(self) -> bool:
        return self.init == "rmp"

    @property
    def group(self) -> str:
        """The run's name without its seed: runs of one group are averaged in the report."""
        return group_name(self.fields(), _DEFAULT_FIELDS)

    @property
    def name(self) -> str:
        return f"{self.group}-seed{self.seed}"

    @property
    def pretrain_key(self) -> str | None:
        """Folder name of the pretraining this run starts from (shared by every run that needs it)."""
        if not self.pretrained:
            return None
        unanchored = "" if self.anchor else "-unanchored"
        # the network picks the pretraining data (``{network}`` in ``pretrain_data``): one pretraining per network
        network = f"-net_{self.network}" if self.network is not None else ""
        network += f"-bench_{self.benchmark}" if self.benchmark is not None else ""
        # only off the default, so the pretrainings saved before the axis keep their folders
        schedule = f"-lr{self.pretrain_schedule}" if self.pretrain_schedule not in (None, "cosine") else ""
        return (f"{self.model}-{self.profile}-r{round(100 * float(self.ratio))}-{self.target_policy}{unanchored}{network}"
                f"{schedule}-seed{self.seed}")

    def fields(self) -> dict[str, Any]:
        return asdict(self)


# the values a run name leaves out (everything else is spelled out in the name)
_DEFAULT_FIELDS = {"profile": "pointwise", "ratio": 0.75, "target_policy": "all", "init_decoder": True, "freeze_encoder": False,
                   "encoder_lr": 1.0, "encoder_warmup": 0, "pretrain_schedule": "cosine",
                   "fraction": 1.0, "anchor": True, "windows": None, "network": None, "benchmark": None, "schedule": "cosine",
                   "ema": None}


# the default pretraining and fine-tuning recipe of an RMP run (the values its name leaves out)
DEFAULT_RECIPE = {axis: _DEFAULT_FIELDS[axis] for axis in PRETRAIN_AXES}


def group_name(fields: dict[str, Any], defaults: dict[str, Any] = _DEFAULT_FIELDS) -> str:
    """``MODEL-TASK-INIT[-ablation...]`` from a run's fields (also read back from result JSONs)."""
    parts = [fields["model"], fields["task"], fields["init"]]
    if fields["init"] == "rmp":
        if fields["profile"] != defaults["profile"] or fields["ratio"] != defaults["ratio"]:
            parts.append(f"{fields['profile']}{round(100 * float(fields['ratio']))}")
        if fields["target_policy"] != defaults["target_policy"]:
            parts.append(f"loss_{fields['target_policy']}")
        if fields["init_decoder"] != defaults["init_decoder"]:
            parts.append("decoder_transferred" if fields["init_decoder"] else "decoder_fresh")
        if fields["freeze_encoder"] != defaults["freeze_encoder"]:
            parts.append("encoder_frozen" if fields["freeze_encoder"] else "encoder_tuned")
        # results written before these axes existed have none: the defaults
        if fields.get("encoder_lr", 1.0) != defaults["encoder_lr"]:
            parts.append(f"elr{float(fields['encoder_lr']):g}")
        if fields.get("encoder_warmup", 0) != defaults["encoder_warmup"]:
            parts.append(f"ewarm{int(fields['encoder_warmup'])}")
        if (fields.get("pretrain_schedule") or "cosine") != defaults["pretrain_schedule"]:
            parts.append(f"prelr{fields['pretrain_schedule']}")
    # a result's ``fields.windows`` is set for every run (the windows it saw); the run set the windows
    # axis when its fraction is None
    if fields["fraction"] is None:
        parts.append(f"w{int(fields['windows'])}")
    elif float(fields["fraction"]) != defaults["fraction"]:
        parts.append(f"data{_percent(fields['fraction'])}")
    if fields.get("network") is not None:  # results written before the axis existed have none
        parts.append(f"net_{fields['network']}")
    if fields.get("benchmark") is not None:
        parts.append(f"bench_{fields['benchmark']}")
    if not fields.get("anchor", True):  # results written before the axis existed are anchored
        parts.append("unanchored")
    if fields.get("schedule", "cosine") != defaults["schedule"]:  # results written before the axis: cosine
        parts.append(f"lr{fields['schedule']}")
    if fields.get("ema") is not None:
        parts.append(f"ema{float(fields['ema']):g}")
    return "-".join(parts)


def group_label(fields: dict[str, Any]) -> str:
    """A row label for tables and figures, e.g. ``AutoBot-Ego, motion, RMP + fine-tune (patchwise 50 %)``."""
    label = f"{MODEL_LABELS.get(fields['model'], fields['model'])}, {fields['task']}, {INIT_LABELS[fields['init']]}"
    if not fields.get("anchor", True):
        label = label.replace(", ", ", unanchored head, ", 1)
    details = []
    if fields["init"] == "rmp":
        details.append(f"{fields['profile']} {_percent(fields['ratio'])} %")
        details.append(f"loss on {fields['target_policy']} cells")
        details.append("transferred decoder" if fields["init_decoder"] else "fresh decoder")
        if fields["freeze_encoder"]:
            details.append("frozen encoder")
        if fields.get("encoder_lr", 1.0) != 1.0:
            details.append(f"encoder at {float(fields['encoder_lr']):g} x the learning rate")
        if fields.get("encoder_warmup", 0):
            details.append(f"encoder held for {int(fields['encoder_warmup'])} steps")
        if (fields.get("pretrain_schedule") or "cosine") == "plateau":
            details.append("pretraining's learning rate halved on plateaus")
    if fields["fraction"] is None:
        details.append(f"{int(fields['windows']):,} training windows")
    elif float(fields["fraction"]) != 1.0:
        details.append(f"{_percent(fields['fraction'])} % of the training windows")
    if fields.get("network") is not None:
        details.append(f"network {fields['network']}")
    if fields.get("benchmark") is not None:
        details.append(f"benchmark {fields['benchmark']}")
    if fields.get("schedule", "cosine") == "plateau":
        details.append("learning rate halved on plateaus")
    if fields.get("ema") is not None:
        details.append(f"weights averaged (EMA {float(fields['ema']):g})")
    return label + (f" ({', '.join(details)})" if details else "")


def _percent(value: float) -> str:
    percent = 100 * float(value)
    return f"{percent:g}"


@dataclass(frozen=True)
class Plateau:
    """Train a stage until validation stops improving: ``patience`` validations without an improvement of
    more than ``min_delta`` in the stage's validation metric, or ``max_steps`` (the safety net)."""

    patience: int
    max_steps: int
    min_delta: float = 0.0

    def describe(self) -> str:
        delta = f" by more than {self.min_delta:g}" if self.min_delta else ""
        return f"until validation has not improved{delta} for {self.patience} validations (at most {self.max_steps} steps)"


@dataclass(frozen=True)
class Budget:
    """Training budget per stage: ``steps`` (of ``data.batch_size`` scenarios) or ``minutes``, or
    ``plateau``: every stage to its own plateau (``pretrain`` and ``finetune`` are None then).

    RMP gets ``pretrain`` + ``finetune``; the scratch baseline the same total (``scratch_total``),
    the ``scratch_ft`` variant ``finetune`` only (with ``plateau``: the steps x batch the same-seed RMP
    run took). Validation runs every ``validate_every`` steps (steps budgets and the plateau's cap
    must be multiples of it, so the last state is validated and saved)."""

    unit: str
    pretrain: float | None
    finetune: float | None
    validate_every: int
    plateau: Plateau | None = None

    @property
    def scratch_total(self) -> float:
        return self.pretrain + self.finetune

    def describe(self, inits: set[str] | frozenset[str] | None = None) -> str:
        """The budget in words, naming only the stages of ``inits`` (the inits a study plans; None:
        every init)."""
        plans = (lambda init: True) if inits is None else inits.__contains__
        unit = "steps" if self.unit == "steps" else "min"
        parts = []
        if self.plateau is not None:
            stages = [name for name, init in (("pretraining", "rmp"), ("fine-tuning", "rmp"), ("scratch_plateau", "scratch_plateau"))
                      if plans(init)]
            if stages:
                parts.append(f"every stage ({', '.join(stages)}) {self.plateau.describe()}")
            if plans("scratch"):
                parts.append("scratch: the steps x batch of the same-seed RMP run")
            if plans("scratch_ft"):
                parts.append("scratch_ft: the fine-tuning steps x batch of the same-seed RMP run")
        else:
            if plans("rmp"):
                parts.append(f"RMP: {self.pretrain:g} {unit} pretraining + {self.finetune:g} {unit} fine-tuning")
            if plans("scratch"):
                parts.append(f"scratch: {self.scratch_total:g} {unit}" + (" (the same total)" if plans("rmp") else ""))
            if plans("scratch_ft"):
                parts.append(f"scratch_ft: {self.finetune:g} {unit} (the fine-tuning budget)")
            if plans("scratch_plateau"):
                parts.append(f"scratch_plateau: until validation has not improved for {DEFAULT_PATIENCE} validations (at most "
                             f"{DEFAULT_CAP_FACTOR:g} x {self.scratch_total:g} {unit})")
        if plans("scratch_time"):
            parts.append("scratch_time: the measured wall-clock of the same-seed RMP run")
        if self.plateau is not None:
            parts.append(f"validating every {self.validate_every} steps")
        return "; ".join(parts)


@dataclass(frozen=True)
class ModelSettings:
    """Extra config files (merged after the stage's file) and ``key=value`` overrides for one backbone."""

    configs: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class Evaluation:
    split: str = "test"
    task: str | None = None  # the evaluation mask; None: the run's training task
    scored: str = "model"  # see SCORED


@dataclass(frozen=True)
class Goal:
    """A claim the study was run to test, read off the results: the rows matching ``row`` against their
    ``reference`` (the fields that differ), on ``metric`` (of ``subset``, or the headline agents), must
    change by at most ``change`` % (negative: a cut; with ``at_least``: by at least, e.g. +15 for a
    baseline that must be that much worse), with the mean +- std ranges apart (``apart``) where the bound
    is beyond zero."""
    label: str
    row: tuple[tuple[str, Any], ...]
    reference: tuple[tuple[str, Any], ...]
    metric: str
    change: float
    at_least: bool = False
    subset: str | None = None
    apart: bool = True

    def reached(self, change: float, spread: str) -> bool:
        """Whether a change of the mean (in %) with that spread verdict meets the goal."""
        if self.at_least:
            return change >= self.change and (not self.apart or self.change <= 0 or spread == "worse")
        return change <= self.change and (not self.apart or self.change >= 0 or spread == "better")

    def describe(self) -> str:
        bound = f"{self.change:+.0f} % or {'more' if self.at_least else 'less'}"
        beyond = self.change > 0 if self.at_least else self.change < 0
        return bound + (", ranges apart" if self.apart and beyond else "")


@dataclass(frozen=True)
class ReportSpec:
    metrics: tuple[str, ...] = ("argoverse/min_ade", "nuscenes/min_ade", "argoverse/min_fde", "argoverse/mr",
                                "argoverse/brier_min_fde")
    # each reference: a label and the fields a row's reference differs in (Δ % tables)
    references: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = (("vs scratch (equal total budget)", (("init", "scratch"),)),)
    figure: str = "bars"  # bars | lines (over ``figure_x``) | curves (validation minADE over wall-clock)
    figure_metric: str = "argoverse/min_ade"
    figure_x: str = "fraction"
    goals: tuple[Goal, ...] = ()


@dataclass
class Study:
    name: str
    title: str
    description: str
    data: Path
    seeds: tuple[int, ...]
    budget: Budget
    models: dict[str, ModelSettings]
    overrides: tuple[str, ...]
    evaluation: Evaluation
    report: ReportSpec
    runs: list[Run]
    source: Path
    defaults: dict[str, Any]
    quick: bool = False
    notes: str = ""
    estimate: str = ""
    pretrain_data: Path | None = None  # None: the pretraining reads ``data`` too

    def data_root(self, run: Run) -> Path:
        """The task data of a run (fine-tuning, scratch, evaluation): ``data``, ``{network}`` and ``{benchmark}`` put in."""
        return fill_root(self.data, run)

    def pretrain_root(self, run: Run) -> Path:
        """The data a run's pretraining reads (train and val): ``pretrain_data`` (else ``data``), placeholders put in."""
        return fill_root(self.pretrain_data if self.pretrain_data is not None else self.data, run)

    def select(self, patterns: list[str] | None) -> list[Run]:
        """The runs whose name or group matches one of ``patterns`` (shell-style, e.g. ``'*-rmp-*'``)."""
        if not patterns:
            return list(self.runs)
        chosen = [r for r in self.runs if any(fnmatch.fnmatchcase(r.name, p) or fnmatch.fnmatchcase(r.group, p) for p in patterns)]
        if not chosen:
            raise ValueError(f"--only {patterns} matches no run of study {self.name!r}; "
                             f"`rmp experiment {self.name} --list` lists them")
        return chosen

    def settings(self, model: str) -> ModelSettings:
        return self.models.get(model, ModelSettings())

    def needs_pair(self, run: Run) -> bool:
        """Whether a run's budget is measured on its RMP pair (``wall_clock_pair``), which runs first:
        ``scratch_time`` always, ``scratch`` and ``scratch_ft`` under a plateau budget."""
        return run.init == "scratch_time" or (self.budget.plateau is not None and run.init in ("scratch", "scratch_ft"))

    def wall_clock_pair(self, run: Run) -> Run:
        """The RMP run (the study's default pretraining recipe, same model, task, data and seed) whose
        measured wall-clock a ``scratch_time`` run gets (and, under a plateau budget, whose steps a
        ``scratch`` or ``scratch_ft`` run gets)."""
        recipe = {axis: self.defaults[axis] for axis in PRETRAIN_AXES}
        pair = make_run({**run.fields(), **recipe, "init": "rmp"})
        if pair not in self.runs:
            raise ValueError(f"{self.source}: {run.name} needs the RMP run {pair.name} in the study (its wall-clock is the budget)")
        return pair


def fill_root(template: str | Path, run: Run) -> Path:
    """A data root template with the run's network and benchmark put in for ``{network}`` and ``{benchmark}``."""
    text = str(template)
    for axis in PLACEHOLDERS:
        if "{" + axis + "}" not in text:
            continue
        value = getattr(run, axis)
        if value is None:
            raise ValueError(f"{run.name}: the data root {template} names {{{axis}}}, but the run sets no {axis} axis")
        text = text.replace("{" + axis + "}", value)
    return Path(text)


def study_path(name: str | Path) -> Path:
    """``configs/experiments/NAME.yaml`` for a study name, or the YAML file given as a path."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise FileNotFoundError(f"study file {path} not found")
        return path
    candidate = STUDY_DIR / f"{name}.yaml"
    if not candidate.exists():
        known = sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))
        raise ValueError(f"unknown study {name!r}; known: {known} (or pass a YAML file)")
    return candidate


def list_studies() -> list[str]:
    return sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))


_TOP_KEYS = {"study", "title", "description", "data", "pretrain_data", "seeds", "budget", "models", "overrides", "defaults", "runs",
             "evaluate", "report", "quick", "notes", "estimate"}
# ``runs``: the quick mode's grids, in place of the study's (e.g. window counts that fit a tiny data set)
_QUICK_KEYS = {"seeds", "budget", "models", "overrides", "keep", "data", "runs"}


def load_study(name: str | Path, quick: bool = False) -> Study:
    """Read a study YAML; with ``quick`` its ``quick:`` section is merged in (tiny budgets and
    networks, fewer seeds, ``keep``: the axis values kept, ``runs``: grids in place of the study's)."""
    path = study_path(name)
    raw = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a study is a mapping")
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    quick_part = raw.get("quick") or {}
    unknown = set(quick_part) - _QUICK_KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys in 'quick' {sorted(unknown)}; known: {sorted(_QUICK_KEYS)}")
    keep: dict[str, list[Any]] = {}
    if quick:
        for key in ("seeds", "data", "runs"):
            if key in quick_part:
                raw[key] = quick_part[key]
        raw["budget"] = {**raw.get("budget", {}), **quick_part.get("budget", {})}
        raw["overrides"] = list(raw.get("overrides") or []) + list(quick_part.get("overrides") or [])
        models = {m: dict(v or {}) for m, v in (raw.get("models") or {}).items()}
        for model, extra in (quick_part.get("models") or {}).items():
            entry = models.setdefault(model, {})
            for key in ("configs", "overrides"):
                entry[key] = list(entry.get(key) or []) + list((extra or {}).get(key) or [])
        raw["models"] = models
        keep = dict(quick_part.get("keep") or {})

    study_name = str(raw.get("study") or path.stem)
    budget = _budget(raw.get("budget"), path)
    seeds = tuple(int(s) for s in raw.get("seeds") or [0])
    defaults = {**_DEFAULT_FIELDS, "task": "motion", **(raw.get("defaults") or {})}
    unknown = set(defaults) - set(AXES)
    if unknown:
        raise ValueError(f"{path}: unknown keys in 'defaults' {sorted(unknown)}; axes: {list(AXES)}")
    runs = expand(raw.get("runs") or [], defaults, seeds, path)
    for axis, values in keep.items():
        if axis not in AXES:
            raise ValueError(f"{path}: quick.keep names {axis!r}, not an axis; axes: {list(AXES)}")
        runs = [r for r in runs if getattr(r, axis) is None or getattr(r, axis) in values]
    if not runs:
        raise ValueError(f"{path}: no runs")
    models = {m: ModelSettings(tuple((v or {}).get("configs") or ()), tuple((v or {}).get("overrides") or ()))
              for m, v in (raw.get("models") or {}).items()}
    evaluation = Evaluation(**(raw.get("evaluate") or {}))
    if evaluation.scored not in SCORED:
        raise ValueError(f"{path}: evaluate.scored must be one of {SCORED}, got {evaluation.scored!r}")
    if evaluation.scored in ("occluded", "occluded_subsets") and evaluation.task != "occlusion":
        raise ValueError(f"{path}: evaluate.scored={evaluation.scored} needs evaluate.task=occlusion")
    study = Study(
        name=study_name, title=str(raw.get("title") or study_name), description=str(raw.get("description") or "").strip(),
        data=Path(str(raw.get("data") or "data/sumo")), seeds=seeds, budget=budget, models=models,
        overrides=tuple(raw.get("overrides") or ()), evaluation=evaluation, report=_report(raw.get("report") or {}, path),
        runs=runs, source=path, defaults=defaults, quick=quick, notes=str(raw.get("notes") or "").strip(),
        estimate=str(raw.get("estimate") or "").strip(),
        pretrain_data=Path(str(raw["pretrain_data"])) if raw.get("pretrain_data") else None,
    )
    templates = [str(t) for t in (study.data, study.pretrain_data) if t is not None]
    for template in templates:
        placeholders = set(re.findall(r"\{([^{}]*)\}", template)) - set(PLACEHOLDERS)
        if placeholders:
            raise ValueError(f"{path}: the data root {template} names {sorted(placeholders)}; only {{network}} and "
                             "{benchmark} are put in")
    for axis in PLACEHOLDERS:
        templated = any("{" + axis + "}" in t for t in templates)
        for run in runs:
            if templated and getattr(run, axis) is None:
                raise ValueError(f"{path}: {run.name} sets no {axis}, but the data roots name {{{axis}}} ({', '.join(templates)})")
            if not templated and getattr(run, axis) is not None:
                raise ValueError(f"{path}: {run.name} sets {axis}={getattr(run, axis)}, but neither data nor pretrain_data names "
                                 f"{{{axis}}} (the axis would change nothing)")
    for run in runs:
        if study.needs_pair(run):
            study.wall_clock_pair(run)
        if run.init == "scratch_plateau" and budget.unit != "steps":
            raise ValueError(f"{path}: {run.name}: scratch_plateau needs a steps budget or budget.plateau (its cap is in steps)")
    return study


def _budget(raw: dict[str, Any] | None, path: Path) -> Budget:
    raw = dict(raw or {})
    unknown = set(raw) - {"unit", "pretrain", "finetune", "validate_every", "plateau"}
    if unknown:
        raise ValueError(f"{path}: unknown keys in 'budget' {sorted(unknown)}")
    if raw.get("plateau") is not None:
        return _plateau_budget(raw, path)
    try:
        budget = Budget(unit=str(raw.get("unit", "steps")), pretrain=float(raw["pretrain"]), finetune=float(raw["finetune"]),
                        validate_every=int(raw.get("validate_every", 100)))
    except KeyError as missing:
        raise ValueError(f"{path}: budget needs {missing.args[0]!r}") from None
    if budget.unit not in UNITS:
        raise ValueError(f"{path}: budget.unit must be one of {UNITS}, got {budget.unit!r}")
    if budget.pretrain <= 0 or budget.finetune <= 0 or budget.validate_every < 1:
        raise ValueError(f"{path}: budgets must be positive, got {budget}")
    if budget.unit == "steps":
        for stage in ("pretrain", "finetune"):
            value = getattr(budget, stage)
            if value != int(value) or int(value) % budget.validate_every:
                raise ValueError(f"{path}: budget.{stage}={value:g} steps is not a multiple of validate_every="
                                 f"{budget.validate_every} (the last state would not be validated and saved)")
    return budget


def _plateau_budget(raw: dict[str, Any], path: Path) -> Budget:
    """``budget: {plateau: {patience, max_steps, min_delta}, validate_every}``: every stage to its plateau."""
    given = raw["plateau"]
    if not isinstance(given, dict):
        raise ValueError(f"{path}: budget.plateau must be a mapping {{patience, max_steps, min_delta}}, got {given!r}")
    unknown = set(given) - {"patience", "max_steps", "min_delta"}
    if unknown:
        raise ValueError(f"{path}: unknown keys in 'budget.plateau' {sorted(unknown)}; known: ['max_steps', 'min_delta', 'patience']")
    fixed = [key for key in ("pretrain", "finetune") if key in raw]
    if fixed:
        raise ValueError(f"{path}: budget.plateau trains every stage to its plateau; budget.{fixed[0]} is not used with it "
                         "(remove it, or remove budget.plateau for a fixed budget)")
    if raw.get("unit", "steps") != "steps":
        raise ValueError(f"{path}: budget.plateau counts steps (its max_steps is the cap); budget.unit must be steps")
    try:
        plateau = Plateau(patience=int(given["patience"]), max_steps=int(given["max_steps"]),
                          min_delta=float(given.get("min_delta", 0.0)))
    except KeyError as missing:
        raise ValueError(f"{path}: budget.plateau needs {missing.args[0]!r}") from None
    budget = Budget(unit="steps", pretrain=None, finetune=None, validate_every=int(raw.get("validate_every", 100)), plateau=plateau)
    if plateau.patience < 1 or plateau.max_steps < 1 or plateau.min_delta < 0 or budget.validate_every < 1:
        raise ValueError(f"{path}: budget.plateau needs patience >= 1, max_steps >= 1, min_delta >= 0, got {given}")
    if plateau.max_steps % budget.validate_every:
        raise ValueError(f"{path}: budget.plateau.max_steps={plateau.max_steps} is not a multiple of validate_every="
                         f"{budget.validate_every} (the last state would not be validated and saved)")
    return budget


def _report(raw: dict[str, Any], path: Path) -> ReportSpec:
    values = dict(raw)
    unknown = set(values) - {"metrics", "references", "figure", "figure_metric", "figure_x", "goals"}
    if unknown:
        raise ValueError(f"{path}: unknown keys in 'report' {sorted(unknown)}")
    if "goals" in values:
        values["goals"] = tuple(_goal(goal, path, i) for i, goal in enumerate(values["goals"]))
    if "metrics" in values:
        values["metrics"] = tuple(values["metrics"])
    if "references" in values:
        values["references"] = tuple((str(r["label"]), tuple((k, v) for k, v in r["set"].items())) for r in values["references"])
    spec = ReportSpec(**values)
    if spec.figure not in ("bars", "lines", "curves"):
        raise ValueError(f"{path}: report.figure must be bars, lines or curves, got {spec.figure!r}")
    return spec


def _goal(raw: Any, path: Path, index: int) -> Goal:
    where = f"{path}: report.goals[{index}]"
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must be a mapping, got {raw!r}")
    unknown = set(raw) - {"label", "row", "reference", "metric", "at_most", "at_least", "subset", "apart"}
    missing = {"label", "row", "reference", "metric"} - set(raw)
    if unknown or missing:
        raise ValueError(f"{where}: " + "; ".join(filter(None, [f"unknown keys {sorted(unknown)}" if unknown else "",
                                                                 f"missing keys {sorted(missing)}" if missing else ""])))
    if ("at_most" in raw) == ("at_least" in raw):
        raise ValueError(f"{where} needs one bound, at_most (a change of at most that %, e.g. -10 for a 10 % cut) or "
                         "at_least (e.g. 15 for a reference that must be 15 % better)")
    for key in ("row", "reference"):
        if not isinstance(raw[key], dict) or not raw[key]:
            raise ValueError(f"{where}.{key} must be a non-empty mapping of run fields, got {raw[key]!r}")
    if raw["reference"].get("init") == "rmp" and raw["row"].get("init") != "rmp":
        raise ValueError(f"{where}: a pretrained reference needs a pretrained row (its recipe comes from the row); state the "
                         "goal the other way round (row: the RMP run, reference: the scratch one)")
    if "/" not in str(raw["metric"]):
        raise ValueError(f"{where}.metric must read CONVENTION/NAME (e.g. nuscenes/min_ade), got {raw['metric']!r}")
    return Goal(label=str(raw["label"]), row=tuple(raw["row"].items()), reference=tuple(raw["reference"].items()),
                metric=str(raw["metric"]), change=float(raw.get("at_most", raw.get("at_least"))), at_least="at_least" in raw,
                subset=None if raw.get("subset") is None else str(raw["subset"]), apart=bool(raw.get("apart", True)))


def expand(grids: list[dict[str, Any]], defaults: dict[str, Any], seeds: tuple[int, ...], path: Path | str = "study") -> list[Run]:
    """Every grid's Cartesian product over its listed axes, filled from ``defaults`` and ``seeds``;
    duplicates (the same run named by two grids) are kept once, in first-seen order."""
    runs: list[Run] = []
    seen: set[str] = set()
    for index, grid in enumerate(grids):
        unknown = set(grid) - set(AXES)
        if unknown:
            raise ValueError(f"{path}: runs[{index}] has unknown axes {sorted(unknown)}; axes: {list(AXES)}")
        if "fraction" in grid and "windows" in grid:
            raise ValueError(f"{path}: runs[{index}] sets both fraction and windows; a run sets one or the other")
        axes = {axis: grid.get(axis, defaults.get(axis)) for axis in AXES}
        if axes["seed"] is None:
            axes["seed"] = list(seeds)
        for axis in ("model", "init"):
            if axes[axis] is None:
                raise ValueError(f"{path}: runs[{index}] sets no {axis!r} (and 'defaults' has none)")
        lists = {axis: value if isinstance(value, list) else [value] for axis, value in axes.items()}
        for values in itertools.product(*lists.values()):
            run = make_run(dict(zip(lists, values)), f"{path}: runs[{index}]")
            if run.name not in seen:
                seen.add(run.name)
                runs.append(run)
    return runs


def make_run(fields: dict[str, Any], where: str = "run") -> Run:
    if fields["init"] not in INITS:
        raise ValueError(f"{where}: init must be one of {INITS}, got {fields['init']!r}")
    if fields["task"] not in TASKS:
        raise ValueError(f"{where}: task must be one of {TASKS}, got {fields['task']!r}")
    fraction, windows = fields.get("fraction", 1.0), fields.get("windows")
    if windows is not None:
        if isinstance(windows, bool) or not isinstance(windows, int) or windows < 1:
            raise ValueError(f"{where}: windows must be a whole number of training windows >= 1, got {windows!r}")
        if fraction is not None and float(fraction) != 1.0:
            raise ValueError(f"{where}: sets fraction={fraction} and windows={windows}; a run sets one or the other")
        fraction = None
    elif fraction is None:
        raise ValueError(f"{where}: sets neither fraction nor windows")
    else:
        fraction = float(fraction)
        if not 0 < fraction <= 1:
            raise ValueError(f"{where}: fraction must be in (0, 1], got {fraction}")
    network, benchmark = fields.get("network"), fields.get("benchmark")
    for axis, value in (("network", network), ("benchmark", benchmark)):
        if value is not None and not (isinstance(value, str) and NETWORK_NAME.fullmatch(value)):
            raise ValueError(f"{where}: {axis} must be a name of letters, digits and _ (put in for {{{axis}}}), got {value!r}")
    anchor = fields.get("anchor", True)
    if not isinstance(anchor, bool):
        raise ValueError(f"{where}: anchor must be true or false, got {anchor!r}")
    schedule = fields.get("schedule", "cosine")
    if schedule not in SCHEDULES:
        raise ValueError(f"{where}: schedule must be one of {SCHEDULES}, got {schedule!r}")
    ema = fields.get("ema")
    if ema is not None and (isinstance(ema, bool) or not isinstance(ema, (int, float)) or not 0 < ema < 1):
        raise ValueError(f"{where}: ema must be a decay in (0, 1) (e.g. 0.995) or null, got {ema!r}")
    values = dict(fields, seed=int(fields["seed"]), fraction=fraction, anchor=anchor, windows=windows, network=network,
                  benchmark=benchmark, schedule=schedule, ema=None if ema is None else float(ema))
    if fields["init"] == "rmp":
        if values["profile"] not in PROFILES:
            raise ValueError(f"{where}: profile must be one of {PROFILES}, got {values['profile']!r}")
        values["ratio"] = float(values["ratio"])
        if not 0 < values["ratio"] < 1:
            raise ValueError(f"{where}: ratio must be in (0, 1), got {values['ratio']}")
        if values["target_policy"] not in ("all", "hidden"):
            raise ValueError(f"{where}: target_policy must be all or hidden, got {values['target_policy']!r}")
        values["init_decoder"] = bool(values["init_decoder"])
        values["freeze_encoder"] = bool(values["freeze_encoder"])
        encoder_lr = values.get("encoder_lr", 1.0)
        if isinstance(encoder_lr, bool) or not isinstance(encoder_lr, (int, float)) or not encoder_lr > 0:
            raise ValueError(f"{where}: encoder_lr must be a number > 0 (1: the task's learning rate), got {encoder_lr!r}")
        warmup = values.get("encoder_warmup", 0)
        if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
            raise ValueError(f"{where}: encoder_warmup must be a whole number of steps >= 0, got {warmup!r}")
        values["encoder_lr"], values["encoder_warmup"] = float(encoder_lr), warmup
        pretrain_schedule = values.get("pretrain_schedule") or "cosine"
        if pretrain_schedule not in SCHEDULES:
            raise ValueError(f"{where}: pretrain_schedule must be one of {SCHEDULES}, got {pretrain_schedule!r}")
        values["pretrain_schedule"] = pretrain_schedule
    else:
        for axis in PRETRAIN_AXES:
            values[axis] = None
    return Run(**values)


def reference_fields(fields: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """The fields of a row's reference (e.g. its scratch baseline): ``changes`` applied, the pretraining
    axes cleared when the reference is not pretrained."""
    result = dict(fields, **changes)
    if result["init"] != "rmp":
        for axis in PRETRAIN_AXES:
            result[axis] = None
    return result

