"""Labelling: the visibility of every agent of a scene by either method, and of every scenario of a
cache (``label_cache``, on several processes), with the ``rmp label-occlusion`` command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from rmp.occlusion.geometry import (
    METHODS,
    OCCLUDED,
    OUT_OF_VIEW,
    UNKNOWN,
    VISIBLE,
    OcclusionConfig,
    _ego_frame_boxes,
    _label_geometry,
)
from rmp.occlusion.grid import OcclusionGrids, _label_grid
from rmp.scenario import HEADING, WIDTH, X, Y, AgentType, Scenario


# ----------------------------------------------------------------------------- labels


def _label(
    states: np.ndarray,
    valid: np.ndarray,
    agent_type: np.ndarray,
    ego_index: int,
    config: OcclusionConfig,
    steps: np.ndarray | None = None,
) -> tuple[np.ndarray, OcclusionGrids | None]:
    """Labels [N, T] int8 by ``config.method``, and the grid of ``steps`` when asked for."""
    boxes_all = _ego_frame_boxes(states, agent_type, ego_index)  # [N, T, 5]
    grids = None
    if config.method == "grid" or steps is not None:
        visibility, grids = _label_grid(boxes_all, valid, ego_index, config, steps=steps)
    if config.method == "geometry":
        visibility = _label_geometry(boxes_all, valid, ego_index, config)
    return visibility, grids


def _check_inputs(states: np.ndarray, valid: np.ndarray, agent_type: np.ndarray, ego_index: int) -> None:
    if states.ndim != 3 or states.shape[:2] != valid.shape or states.shape[2] <= WIDTH:
        raise ValueError(f"states {states.shape} / valid {valid.shape}: expected [N, T, F] and [N, T]")
    if agent_type.shape != valid.shape[:1]:
        raise ValueError(f"agent_type has shape {agent_type.shape}, expected [{valid.shape[0]}]")
    if not 0 <= ego_index < valid.shape[0]:
        raise ValueError(f"ego index {ego_index} out of range for {valid.shape[0]} agents")
    if not np.isfinite(np.asarray(states)[valid][:, [X, Y, HEADING]]).all():
        raise ValueError("NaN or infinite position / heading in a valid cell")


def label_visibility(
    states: np.ndarray,
    valid: np.ndarray,
    agent_type: np.ndarray,
    ego_index: int,
    config: OcclusionConfig = OcclusionConfig(),
) -> np.ndarray:
    """Visibility of every agent from ``ego_index``'s point of view.

    ``states``: [N, T, F] in ``FEATURES`` order (any frame; metres, radians), ``valid``: [N, T],
    ``agent_type``: [N]. Returns [N, T] int8 ``Visibility``: UNKNOWN where the cell is invalid or the
    ego is invalid at that step, VISIBLE for the ego itself, else VISIBLE / OCCLUDED / OUT_OF_VIEW
    by ``config.method`` (see the module docstring for the rules).
    """
    states, valid, agent_type = np.asarray(states), np.asarray(valid, dtype=bool), np.asarray(agent_type)
    _check_inputs(states, valid, agent_type, ego_index)
    return _label(states, valid, agent_type, ego_index, config)[0]


def occlusion_grids(
    states: np.ndarray,
    valid: np.ndarray,
    agent_type: np.ndarray,
    ego_index: int,
    steps: Sequence[int],
    config: OcclusionConfig = OcclusionConfig(),
) -> tuple[np.ndarray, OcclusionGrids]:
    """``label_visibility`` (by ``config.method``) plus, at ``steps``, the ``"grid"`` method's
    occupied / seen cells, the ego-frame boxes and which boxes block."""
    states, valid, agent_type = np.asarray(states), np.asarray(valid, dtype=bool), np.asarray(agent_type)
    _check_inputs(states, valid, agent_type, ego_index)
    steps_array = np.asarray(steps, dtype=np.int64)
    if ((steps_array < 0) | (steps_array >= valid.shape[1])).any():
        raise ValueError(f"steps {list(steps_array)} out of range for {valid.shape[1]} steps")
    visibility, grids = _label(states, valid, agent_type, ego_index, config, steps=steps_array)
    assert grids is not None
    return visibility, grids


def choose_ego(
    valid: np.ndarray,
    agent_type: np.ndarray,
    ego: int | None = None,
    rng: np.random.Generator | None = None,
    fallback: int | None = None,
) -> int:
    """The ego: ``ego`` when given, else a random vehicle valid at every step (drawn with ``rng``).

    ``valid``: [N, T], ``agent_type``: [N]. When no vehicle is valid throughout, ``fallback`` (e.g.
    the dataset's recording vehicle) is used if given; otherwise ``ValueError``.
    """
    n = valid.shape[0]
    if ego is not None:
        if not 0 <= ego < n:
            raise ValueError(f"ego index {ego} out of range for {n} agents")
        return int(ego)
    candidates = np.flatnonzero(np.asarray(valid).all(axis=1) & (np.asarray(agent_type) == int(AgentType.VEHICLE)))
    if len(candidates) == 0:
        if fallback is not None:
            return int(fallback)
        raise ValueError("no vehicle is valid over the whole window; pass an ego index")
    rng = rng if rng is not None else np.random.default_rng(0)
    return int(rng.choice(candidates))


def label_scenario(
    scenario: Scenario,
    ego: int | None = None,
    seed: int | np.random.Generator = 0,
    config: OcclusionConfig = OcclusionConfig(),
) -> tuple[np.ndarray, int]:
    """Label one scenario: (visibility [N, T] int8, ego index). The ego is ``ego`` or a random
    vehicle valid throughout (``seed``: an int or a numpy Generator), else the scenario's ego."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    chosen = choose_ego(scenario.valid, scenario.agent_type, ego, rng, fallback=scenario.ego_index)
    return label_visibility(scenario.states, scenario.valid, scenario.agent_type, chosen, config), chosen


# ----------------------------------------------------------------------------- caches


@dataclasses.dataclass
class OcclusionSummary:
    """What ``label_cache`` did. Counts are agent-steps (valid cells), ego included as VISIBLE."""

    path: Path
    scenarios: int
    agent_steps: int
    visible: int
    occluded: int
    out_of_view: int
    # scenarios observed from another agent than asked: a random vehicle valid throughout where the
    # recording ego is not, or the cache's ego where no vehicle is valid throughout
    fallback_egos: int
    seconds: float
    method: str = "geometry"  # OcclusionConfig.method
    observer: str = "recording"  # recording | random | given index
    # views per window (``observers``): the counts above are view 0's (the labels in ``visibility``);
    # ``missing_views``: views 1.. left without an observer (-1, labels all UNKNOWN) where a window
    # has too few vehicles valid throughout; ``occluded_all_views``: occluded agent-steps of every view
    views: int = 1
    missing_views: int = 0
    occluded_all_views: int = 0

    def explain(self) -> str:
        """One line on whose view the labels take and what ``fallback_egos`` counts."""
        if self.observer == "recording":
            text = (f"observed from the recording vehicle (the cache's ego); {self.fallback_egos} of {self.scenarios} "
                    "scenarios where it is not valid over the whole window used a random vehicle valid throughout "
                    "(or the ego itself when there is none)")
        elif self.observer == "random":
            text = (f"observed from a random vehicle valid over the whole window (the source has no recording vehicle); "
                    f"{self.fallback_egos} of {self.scenarios} scenarios with no such vehicle used the cache's ego")
        else:
            text = "observed from the given agent index in every scenario"
        if self.views > 1:
            text += (f"; {self.views} views per window (view 0 as said, the others from other vehicles valid throughout): "
                     f"{self.missing_views} of {self.scenarios * (self.views - 1)} extra views had no such vehicle "
                     f"(observer -1, labels UNKNOWN); {self.occluded_all_views} occluded agent-steps over all views")
        return text

    def as_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["path"] = str(self.path)
        return values


def scenario_rng(seed: int, index: int) -> np.random.Generator:
    """The generator that draws the ego of cache scenario ``index``: one per scenario, so the
    choice does not depend on sharding or workers."""
    return np.random.default_rng([int(seed), int(index)])


OBSERVERS = ("auto", "recording", "random")


def recording_observer(manifest: dict[str, Any]) -> bool:
    """Whether a cache's ego is the vehicle that recorded the scene (readers say so in the manifest's
    ``extra.ego``; the SUMO benchmark's ego is a simulated recording vehicle)."""
    if manifest.get("source") == "sumo":
        return True
    return str((manifest.get("extra") or {}).get("ego", "")).startswith("recording vehicle")


def label_row(
    row: dict[str, np.ndarray], index: int, ego: int | None, seed: int, config: OcclusionConfig, recording: bool = False
) -> tuple[np.ndarray, int, bool]:
    """Label one cache row (``ScenarioCache[index]``): (visibility [A, T] int8, ego, fell back).

    ``recording``: observe from the cache's ego (the recording vehicle) when it is valid over the
    whole window; otherwise (and without ``recording``) from a random vehicle valid throughout."""
    valid = np.asarray(row["valid"], dtype=bool)
    agent_type = np.asarray(row["agent_type"])
    if ego is None and recording and valid[int(row["ego_index"])].all():
        ego = int(row["ego_index"])
        fell_back = False
    elif ego is None:
        candidates = valid.all(axis=1) & (agent_type == int(AgentType.VEHICLE))
        fell_back = not candidates.any()
    else:
        fell_back = False
    chosen = choose_ego(valid, agent_type, ego, scenario_rng(seed, index), fallback=int(row["ego_index"]))
    return _label_from(np.asarray(row["states"]), valid, agent_type, chosen, config), chosen, fell_back


def _label_from(
    states: np.ndarray, valid: np.ndarray, agent_type: np.ndarray, observer: int, config: OcclusionConfig
) -> np.ndarray:
    """Labels [A, T] int8 of one cache row from ``observer``'s point of view."""
    # only agents with a valid cell are processed; padding rows stay UNKNOWN
    keep = np.flatnonzero(valid.any(axis=1) | (np.arange(len(valid)) == observer))
    visibility = np.full(valid.shape, UNKNOWN, dtype=np.int8)
    local_observer = int(np.searchsorted(keep, observer))
    visibility[keep] = label_visibility(states[keep], valid[keep], agent_type[keep], local_observer, config)
    return visibility


def views_rng(seed: int, index: int) -> np.random.Generator:
    """The generator that draws the observers of views 1.. of cache scenario ``index``: one per
    scenario, apart from ``scenario_rng`` (view 0's draw), so neither depends on the other, on
    sharding or on workers."""
    return np.random.default_rng([int(seed), int(index), 1])


def label_row_views(
    row: dict[str, np.ndarray], index: int, ego: int | None, seed: int, config: OcclusionConfig, recording: bool = False,
    observers: int = 1,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Label one cache row from ``observers`` points of view: (visibility [V, A, T] int8, observer
    of each view [V] int16, whether view 0 fell back).

    View 0 is ``label_row``'s. Views 1..V-1 are observed from distinct vehicles valid over the whole
    window other than view 0's observer, drawn without replacement (``views_rng``); where there are
    fewer such vehicles than V-1, the views left over have observer -1 and labels all UNKNOWN."""
    if observers < 1:
        raise ValueError(f"observers must be >= 1, got {observers}")
    first, chosen, fell_back = label_row(row, index, ego, seed, config, recording)
    valid = np.asarray(row["valid"], dtype=bool)
    agent_type = np.asarray(row["agent_type"])
    visibility = np.full((observers,) + valid.shape, UNKNOWN, dtype=np.int8)  # [V, A, T]
    egos = np.full(observers, -1, dtype=np.int16)  # [V]
    visibility[0], egos[0] = first, chosen
    if observers > 1:
        full_vehicles = valid.all(axis=1) & (agent_type == int(AgentType.VEHICLE))
        full_vehicles[chosen] = False
        candidates = np.flatnonzero(full_vehicles)
        drawn = views_rng(seed, index).choice(candidates, size=min(observers - 1, len(candidates)), replace=False)
        states = np.asarray(row["states"])
        for view, observer in enumerate(drawn, start=1):
            visibility[view] = _label_from(states, valid, agent_type, int(observer), config)
            egos[view] = observer
    return visibility, egos, fell_back


_WORKER_CACHE: Any = None


def _worker_init(cache_path: str) -> None:
    global _WORKER_CACHE
    from rmp.data.cache import ScenarioCache

    _WORKER_CACHE = ScenarioCache(cache_path, check_labels=False)  # being re-labelled: its labels may disagree


def _worker_label(
    indices: Sequence[int], ego: int | None, seed: int, config: OcclusionConfig, recording: bool = False, observers: int = 1
) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    return [label_row_views(_WORKER_CACHE[i], i, ego, seed, config, recording, observers) for i in indices]


def label_cache(
    cache_path: str | Path,
    ego: int | None = None,
    seed: int = 0,
    config: OcclusionConfig = OcclusionConfig(),
    workers: int = 1,
    progress: bool = False,
    observer: str = "auto",
    observers: int = 1,
) -> OcclusionSummary:
    """Label every scenario of a cache and store ``visibility`` (int8 [A, T]) and ``occlusion_ego``
    (int16) in each shard (new files written atomically; existing arrays are never changed in place).

    ``ego``: one agent index for every scenario (0 is the cache's anchor), or ``None``: then
    ``observer`` decides. ``"recording"`` (the default ``"auto"`` where the source has a recording
    vehicle: Argoverse, nuScenes, ScenarioNet's sdc, SUMO) observes from the cache's ego; ``"random"`` (``"auto"``
    elsewhere: INTERACTION, nuScenes) from a random vehicle valid over the whole window, drawn from
    ``seed`` and the scenario's index (so the result does not depend on ``workers``). A scenario
    whose recording ego is not valid throughout gets a random vehicle; one with no vehicle valid
    throughout gets the cache's ego: both are counted in ``fallback_egos``.
    ``observers`` V > 1 also stores ``visibility_views`` (int8 [V, A, T]) and ``occlusion_egos``
    (int16 [V]): view 0 is the labelling above (equal to ``visibility`` / ``occlusion_ego``), views
    1..V-1 are seen from other vehicles valid throughout, drawn from ``seed`` and the scenario's index
    (``label_row_views``); missing ones have observer -1 and labels all UNKNOWN. With V = 1 the view
    arrays of an earlier labelling are removed.
    Open a fresh ``ScenarioCache`` afterwards: an existing one keeps its old memory maps.
    One run at a time per cache (the cache folder's lock; a second is a ``CacheError``). A run killed
    part-way leaves shards of two labellings, which training and evaluation refuse until a run
    completes (``rmp.data.cache.label_problems`` names the command).
    """
    from rmp.data.cache import VIEW_ARRAYS, ScenarioCache, replace_shard_arrays

    started = time.perf_counter()
    cache = ScenarioCache(cache_path, check_labels=False)  # labels that disagree are what a new run repairs
    if ego is not None and not 0 <= ego < cache.config.max_agents:
        raise ValueError(f"ego index {ego} out of range for a cache of {cache.config.max_agents} agents")
    if observer not in OBSERVERS:
        raise ValueError(f"observer must be one of {OBSERVERS}, got {observer!r}")
    if isinstance(observers, bool) or not isinstance(observers, (int, np.integer)) or observers < 1:
        raise ValueError(f"observers must be a whole number >= 1, got {observers!r}")
    observers = int(observers)
    recording = observer == "recording" or (observer == "auto" and recording_observer(cache.manifest))
    counts = np.zeros(4, dtype=np.int64)  # occluded, visible, out of view, agent-steps (view 0)
    occluded_all_views = 0
    fallbacks = missing_views = 0
    offset = 0
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(str(cache.path),)) if workers > 1 else None
    bar = None

    def label_shard(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        nonlocal offset, fallbacks, missing_views, occluded_all_views, bar
        if progress and bar is None:  # opened here, once the cache's lock is held
            from tqdm.auto import tqdm

            bar = tqdm(total=len(cache), desc="label-occlusion", unit="scenario")
        count = int(arrays["valid"].shape[0])
        indices = list(range(offset, offset + count))
        offset += count
        if pool is None:
            results: Iterator[tuple[np.ndarray, np.ndarray, bool]] = (
                label_row_views({name: arrays[name][i - indices[0]] for name in ("states", "valid", "agent_type", "ego_index")},
                                i, ego, seed, config, recording, observers)
                for i in indices
            )
        else:
            chunk = max(1, -(-count // (4 * workers)))
            parts = [indices[k : k + chunk] for k in range(0, count, chunk)]
            repeat = len(parts)
            mapped = pool.map(_worker_label, parts, [ego] * repeat, [seed] * repeat, [config] * repeat, [recording] * repeat,
                              [observers] * repeat)
            results = (item for part in mapped for item in part)
        shard_views = np.full((count, observers) + arrays["valid"].shape[1:], UNKNOWN, dtype=np.int8)  # [count, V, A, T]
        shard_egos = np.full((count, observers), -1, dtype=np.int16)  # [count, V]
        for k, (visibility, chosen, fell_back) in enumerate(results):
            shard_views[k] = visibility
            shard_egos[k] = chosen
            fallbacks += int(fell_back)
            if bar is not None:
                bar.update(1)
        shard_vis = shard_views[:, 0]  # [count, A, T]
        counts[0] += int((shard_vis == OCCLUDED).sum())
        counts[1] += int((shard_vis == VISIBLE).sum())
        counts[2] += int((shard_vis == OUT_OF_VIEW).sum())
        counts[3] += int((shard_vis != UNKNOWN).sum())
        occluded_all_views += int((shard_views == OCCLUDED).sum())
        missing_views += int((shard_egos[:, 1:] < 0).sum())
        # every array of the shard in one atomic step (a killed re-labelling never leaves new
        # visibility beside old egos or views)
        values = {"visibility": np.ascontiguousarray(shard_vis), "occlusion_ego": shard_egos[:, 0].copy()}
        if observers > 1:
            values.update(visibility_views=shard_views, occlusion_egos=shard_egos)
        return values

    # the parameters that made the labels, stored with them; ``observers`` only where there are
    # views, so a single-observer labelling keeps the record (and digest) it always had
    record = {"ego": ego, "observer": "given index" if ego is not None else ("recording" if recording else "random"), "seed": seed,
              **dataclasses.asdict(config)}
    if observers > 1:
        record["observers"] = observers
    stale = () if observers > 1 else VIEW_ARRAYS  # views of an earlier labelling never outlive it
    try:
        replace_shard_arrays(cache, label_shard, record, remove=stale)
    finally:
        if pool is not None:
            pool.shutdown()
        if bar is not None:
            bar.close()
    return OcclusionSummary(
        path=Path(cache_path),
        scenarios=offset,
        agent_steps=int(counts[3]),
        visible=int(counts[1]),
        occluded=int(counts[0]),
        out_of_view=int(counts[2]),
        fallback_egos=fallbacks,
        seconds=time.perf_counter() - started,
        method=config.method,
        observer="given index" if ego is not None else ("recording" if recording else "random"),
        views=observers,
        missing_views=missing_views,
        occluded_all_views=occluded_all_views,
    )


# ----------------------------------------------------------------------------- command line


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``OcclusionConfig`` options (shared by ``rmp label-occlusion`` and ``rmp plot occlusion``)."""
    default = OcclusionConfig()
    group = parser.add_argument_group("occlusion labels (metres)")
    group.add_argument(
        "--method", choices=METHODS, default=default.method,
        help="geometry: exact line of sight; grid: the reference's occupancy-grid ray tracing (default %(default)s)",
    )
    group.add_argument("--cell-size", type=float, default=default.cell_size, help="grid cell size, for --method grid and the grid figure (default %(default)s)")
    group.add_argument("--behind", type=float, default=default.behind, help="field of view behind the ego (default %(default)s)")
    group.add_argument("--ahead", type=float, default=default.ahead, help="field of view ahead of the ego (default %(default)s)")
    group.add_argument("--side", type=float, default=default.side, help="field of view to each side (default %(default)s)")


def label_command(cache_path: str | Path, record: dict[str, Any]) -> str:
    """The ``rmp label-occlusion`` command that labels a cache as ``record`` says (a shard's
    ``meta.json`` ``labels``, written by ``label_cache``); options at their default are left out."""
    default = OcclusionConfig()
    words = ["rmp", "label-occlusion", shlex.quote(str(cache_path))]
    observer = record.get("observer")
    if observer == "given index":
        words += ["--ego", str(record.get("ego"))]
    elif observer in ("recording", "random"):
        words += ["--observer", observer]
    if record.get("observers", 1) != 1:
        words += ["--observers", str(record["observers"])]
    if record.get("seed", 0) != 0:
        words += ["--seed", str(record["seed"])]
    words += ["--method", str(record.get("method", default.method))]
    for name in ("cell_size", "behind", "ahead", "side"):
        if name in record and record[name] != getattr(default, name):
            words += [f"--{name.replace('_', '-')}", str(record[name])]
    if record.get("extra_rays", 0):  # no flag: only label_cache(config=OcclusionConfig(extra_rays=...)) sets it
        words.append(f"# and extra_rays={record['extra_rays']} through rmp.occlusion.label_cache")
    return " ".join(words)


def config_from_args(args: argparse.Namespace) -> OcclusionConfig:
    return OcclusionConfig(cell_size=args.cell_size, behind=args.behind, ahead=args.ahead, side=args.side, method=args.method)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rmp label-occlusion CACHE [--ego I] [--seed S] [--observers V] [--method geometry|grid] ...``."""
    from rmp.data.cache import count_argument  # a whole number >= 1, refused while parsing otherwise

    parser.add_argument("cache", help="scenario cache folder (one split)")
    parser.add_argument("--ego", type=int, default=None, help="agent index to use as ego in every scenario (overrides --observer)")
    parser.add_argument("--observer", choices=OBSERVERS, default="auto",
                        help="whose view: the recording vehicle (the cache's ego), a random vehicle valid throughout, or auto: "
                             "recording where the source has one (Argoverse, nuScenes, ScenarioNet, SUMO), else random (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed for the random ego (default %(default)s)")
    parser.add_argument("--observers", type=count_argument, default=1, metavar="V",
                        help="views per window: view 0 as --observer / --ego says, views 1..V-1 from other vehicles valid "
                             "throughout (observer -1, labels UNKNOWN where there are too few); stored as visibility_views "
                             "and occlusion_egos (default %(default)s: only visibility)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default %(default)s)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run ``rmp label-occlusion``; prints the summary as JSON. Returns the exit status."""
    summary = label_cache(args.cache, ego=args.ego, seed=args.seed, config=config_from_args(args), workers=args.workers, progress=True,
                          observer=args.observer, observers=args.observers)
    print(json.dumps(summary.as_dict(), indent=2))
    print(summary.explain())
    return 0
