"""Windows: simulation runs planned per split, their tracks cut into scenario windows of 2 s history +
3 s future (benchmark ``v1``; 6 s future in ``v2``, ``rmp.data.sumo.versions``) around ego vehicles,
and ``rmp data sumo``, which writes them as caches.

The ego policy (``--ego``) says which vehicle a window is cut around: ``random`` draws any vehicle
recorded over the window; ``interacting`` scripts braking, stops and lane changes in the simulation
(``rmp.data.sumo.episodes``) and draws egos that lead or cross a scored agent (``rmp.data.sumo.egos``),
first among the vehicles with an episode in the window's future.

Each simulation run is one work item (and one shard) of the cache writer. Splits come from disjoint
simulation seeds, so no window is shared between train, val and test, and the same seed gives the
same data.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from rmp.data.cache import CacheConfig, CacheSummary, Skip, count_argument, work_folder, write_cache
from rmp.data.sumo.egos import EGO_POLICIES, EGO_RULES, check_ego_policy, in_lane_followers, path_crossers
from rmp.data.sumo.episodes import Episode, EpisodeScript
from rmp.data.sumo.networks import NETWORKS, NetworkError, NetworkSpec
from rmp.data.sumo.tools import SumoError
from rmp.data.sumo.traffic import TIME_STEP, Simulation, SimulationRun, Tracks, simulate
from rmp.data.sumo.versions import V1, VERSIONS, BenchmarkVersion, benchmark_version
from rmp.scenario import AgentType, Scenario


SOURCE = "sumo"
HISTORY_STEPS = V1.history_steps  # 2 s observed (v1; other versions: ``rmp.data.sumo.versions``)
FUTURE_STEPS = V1.future_steps  # 3 s to predict
WINDOW_STEPS = HISTORY_STEPS + FUTURE_STEPS
SPLITS: tuple[str, ...] = ("train", "val", "test")


# ----------------------------------------------------------------------------- plan


SPLIT_CODES: dict[str, int] = {split: code for code, split in enumerate(SPLITS)}
RUNS_PER_SPLIT_LIMIT = 100_000
EGOS_PER_START = 5  # windows planned per start time when sizing a run's duration


def run_seed(seed: int, split: str, index: int) -> int:
    """The simulation seed of run ``index`` of ``split``: distinct across splits and runs."""
    if split not in SPLIT_CODES:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if not 0 <= index < RUNS_PER_SPLIT_LIMIT:
        raise ValueError(f"run index {index} outside [0, {RUNS_PER_SPLIT_LIMIT})")
    value = (seed * len(SPLITS) + SPLIT_CODES[split]) * RUNS_PER_SPLIT_LIMIT + index
    if not 0 <= value < 2**31:  # SUMO and netgenerate take 32-bit seeds
        raise ValueError(f"seed {seed} too large: use 0 <= seed < {2**31 // (len(SPLITS) * RUNS_PER_SPLIT_LIMIT)}")
    return value


def plan_runs(
    split: str,
    windows: int,
    seed: int = 0,
    networks: Sequence[NetworkSpec] = NETWORKS,
    windows_per_run: int = 1000,
    warmup: float = 60.0,
    stride: float = 1.0,
    min_span: float = 60.0,
    version: str | BenchmarkVersion = V1,
) -> list[SimulationRun]:
    """Split ``windows`` of one split over simulation runs, cycling through ``networks``.

    Every network gets at least one run; a run's duration (seconds) covers the warm-up, then
    enough start times for its quota at ``EGOS_PER_START`` windows each (at least ``min_span``
    seconds, or one start per window when the quota is smaller) and one window of ``version``.
    """
    version = benchmark_version(version)
    if windows <= 0:
        return []
    if not networks:
        raise ValueError("no networks to simulate")
    count = max(len(networks), math.ceil(windows / windows_per_run))
    base, extra = divmod(windows, count)
    runs = []
    for index in range(count):
        quota = base + (1 if index < extra else 0)
        if quota == 0:
            continue
        # at least one start time per window up to min_span, for variety in small runs
        span = max(min(min_span, quota * stride), math.ceil(quota / EGOS_PER_START) * stride)
        duration = warmup + span + version.window_steps * TIME_STEP
        network = networks[index % len(networks)]
        runs.append(SimulationRun(split, index, network, run_seed(seed, split, index), float(duration), quota, warmup, stride,
                                  version=version))  # fmt: skip
    return runs


# ----------------------------------------------------------------------------- windows


def window_candidates(tracks: Tracks, starts: np.ndarray, window_steps: int = WINDOW_STEPS) -> np.ndarray:
    """All (start step, ego track) pairs [M, 2] where a vehicle track covers the whole window of
    ``window_steps``."""
    vehicles = np.flatnonzero(tracks.agent_type == int(AgentType.VEHICLE))
    if len(vehicles) == 0 or len(starts) == 0:
        return np.zeros((0, 2), np.int64)
    covers = (tracks.first[vehicles][None, :] <= starts[:, None]) & (
        tracks.last[vehicles][None, :] >= starts[:, None] + window_steps - 1
    )  # [starts, vehicles]
    start_index, vehicle_index = np.nonzero(covers)
    return np.stack([starts[start_index], vehicles[vehicle_index]], axis=1).astype(np.int64)


def window_agents(simulation: Simulation, start: int, ego: int) -> tuple[np.ndarray, np.ndarray]:
    """The tracks [N] of the window starting at step ``start`` around ego track ``ego``: the ego
    first, then every track within ``run.agent_radius`` of it at the last history step, nearest
    first; and their distances [N] to the ego there (metres)."""
    run, tracks = simulation.run, simulation.tracks
    last_history = start + run.version.history_steps - 1
    present = np.flatnonzero((tracks.first <= last_history) & (tracks.last >= last_history))
    position = tracks.states[tracks.offset[present] + last_history - tracks.first[present], :2].astype(np.float64)
    ego_position = tracks.states[tracks.offset[ego] + last_history - tracks.first[ego], :2].astype(np.float64)
    distance = np.linalg.norm(position - ego_position, axis=1)
    near = (distance <= run.agent_radius) & (present != ego)
    order = np.argsort(distance[near], kind="stable")
    agents = np.concatenate([[ego], present[near][order]]).astype(np.int64)  # ego first, then by distance
    return agents, np.concatenate([[0.0], distance[near][order]])


def make_window(simulation: Simulation, start: int, ego: int, rng: np.random.Generator, rule: str = "random") -> Scenario | Skip:
    """The scenario of the window starting at step ``start`` around ego track ``ego``.

    ``rule`` says what chose the ego (``rmp.data.sumo.egos.EGO_RULES``); for ``leader`` and
    ``crossing`` the focal agent is drawn among the moving agents the ego constrains. The metadata
    holds ``ego_rule``, ``ego_episode`` (the kind of a scripted episode of the ego that starts in the
    window's future, else None) and, where the tracks have lanes, ``follows_ego`` [N] bool: who
    follows the ego in lane within 30 m at the last history step (``in_lane_followers``).
    """
    if rule not in EGO_RULES:
        raise ValueError(f"unknown ego rule {rule!r}; expected one of {', '.join(EGO_RULES)}")
    run, tracks = simulation.run, simulation.tracks
    history, future = run.version.history_steps, run.version.future_steps
    last_history = start + history - 1
    scenario_id = f"{run.name}-{start:05d}-{tracks.ids[ego]}"
    agents, agent_distance = window_agents(simulation, start, ego)

    steps = np.arange(start, start + history + future)
    rows, valid = tracks.rows(agents, steps)  # [N, T]
    states = tracks.states[rows]  # [N, T, F]
    states[~valid] = 0.0
    if not valid.any() or not valid[0].all():
        return Skip(scenario_id, "window has no agent valid over it (ego track incomplete)")

    full = valid.all(axis=1)
    travelled = np.linalg.norm(np.diff(states[:, :, :2], axis=1), axis=-1).sum(axis=1)  # [N] metres
    movers = full & (travelled >= 1.0)
    movers[0] = False
    scored = valid[:, history - 1] & valid[:, history:].all(axis=1)
    follows = in_lane_followers(tracks, agents, ego, last_history)
    focal_pool = np.zeros(0, dtype=np.int64)
    if rule != "random":  # the focal agent is one whose future the ego's plan constrains
        focal_pool = np.flatnonzero(movers & scored & (follows | path_crossers(states, valid, 0, history)))
    if len(focal_pool) == 0:
        focal_pool = np.flatnonzero(movers & (agent_distance <= run.focal_radius))
    if len(focal_pool) == 0:
        focal_pool = np.flatnonzero(movers)
    focal = int(rng.choice(focal_pool)) if len(focal_pool) else 0
    metadata = {"network": run.network.name, "seed": run.seed, "split": run.split, "start_time": start * TIME_STEP,
                "ego_rule": rule, "ego_episode": ego_episode(simulation, start, ego)}  # fmt: skip
    if tracks.has_lanes:
        metadata["follows_ego"] = follows

    ego_position = states[0, history - 1, :2].astype(np.float64)
    map_points, map_valid, map_type = simulation.road.query(ego_position, run.map_radius)
    return Scenario(
        scenario_id=scenario_id,
        source=SOURCE,
        states=states,
        valid=valid,
        agent_type=tracks.agent_type[agents].copy(),
        track_ids=tracks.ids[agents].copy(),
        ego_index=0,
        focal_index=focal,
        scored=scored,
        history_steps=history,
        future_steps=future,
        time_step=TIME_STEP,
        map_points=map_points,
        map_valid=map_valid,
        map_type=map_type,
        metadata=metadata,
    )


# an episode counts for a window when it starts in the window's future with at least this many
# future steps left (a lane change or a stop needs a moment to show)
EPISODE_LEAD_STEPS = 10


def ego_episode(simulation: Simulation, start: int, ego: int, by_vehicle: dict[str, list[Episode]] | None = None) -> str | None:
    """The kind of the first scripted episode of track ``ego`` that starts in the future of the window
    at ``start`` (``EPISODE_LEAD_STEPS`` before its end at the latest), else None. ``by_vehicle``:
    the simulation's episodes grouped by vehicle id, when asking for many windows."""
    if by_vehicle is None:
        by_vehicle = _episodes_by_vehicle(simulation)
    version = simulation.run.version
    last_history = start + version.history_steps - 1
    vehicle = str(simulation.tracks.ids[ego]).split("#")[0]  # pieces after a teleport are "<id>#1"...
    for episode in by_vehicle.get(vehicle, ()):
        if last_history < episode.start <= last_history + version.future_steps - EPISODE_LEAD_STEPS:
            return episode.kind
    return None


def _episodes_by_vehicle(simulation: Simulation) -> dict[str, list[Episode]]:
    grouped: dict[str, list[Episode]] = {}
    for episode in simulation.episodes:
        grouped.setdefault(episode.vehicle, []).append(episode)
    return grouped


def interacting_rule(simulation: Simulation, start: int, ego: int) -> str | None:
    """``leader`` or ``crossing`` (``rmp.data.sumo.egos``) when track ``ego`` leads or crosses a scored
    agent of the window at ``start``, else None."""
    tracks, history = simulation.tracks, simulation.run.version.history_steps
    agents, _ = window_agents(simulation, start, ego)
    rows, valid = tracks.rows(agents, np.arange(start, start + simulation.run.version.window_steps))  # [N, T]
    scored = valid[:, history - 1] & valid[:, history:].all(axis=1)
    scored[0] = False
    if (in_lane_followers(tracks, agents, ego, start + history - 1) & scored).any():
        return "leader"
    if (path_crossers(tracks.states[rows], valid, 0, history) & scored).any():
        return "crossing"
    return None


def interacting_pairs(
    simulation: Simulation, pairs: np.ndarray, rng: np.random.Generator, count: int
) -> list[tuple[int, int, str]]:
    """Up to ``count`` (start, ego track, rule) from the candidates ``pairs`` [M, 2] whose ego leads or
    crosses a scored agent, in time order.

    Candidates are tried in a random (seeded) order, those whose ego has a scripted episode in the
    window's future first, until ``count`` qualify.
    """
    by_vehicle = _episodes_by_vehicle(simulation)
    has_episode = np.array([ego_episode(simulation, int(start), int(ego), by_vehicle) is not None
                            for start, ego in pairs], dtype=bool)  # fmt: skip
    order = rng.permutation(len(pairs))
    order = order[np.argsort(~has_episode[order], kind="stable")]
    chosen = []
    for index in order:
        if len(chosen) == count:
            break
        start, ego = int(pairs[index, 0]), int(pairs[index, 1])
        rule = interacting_rule(simulation, start, ego)
        if rule is not None:
            chosen.append((start, ego, rule))
    return sorted(chosen)


def cut_windows(simulation: Simulation, ego: str = "random") -> Iterator[Scenario | Skip]:
    """Up to ``run.windows`` windows around egos chosen by the policy ``ego`` (seeded).

    Start times run every ``run.stride`` seconds after ``run.warmup``; an ego is a motor vehicle
    recorded over the whole window. ``random``: (start, ego) pairs drawn at random from all
    candidates; ``interacting``: from those whose ego leads or crosses a scored agent
    (``interacting_pairs``). Windows come out in time order.
    """
    check_ego_policy(ego)
    run, tracks = simulation.run, simulation.tracks
    if len(tracks) == 0:
        return
    stride = max(1, int(round(run.stride / TIME_STEP)))
    first_start = int(round(run.warmup / TIME_STEP))
    last_start = int(tracks.last.max()) - run.version.window_steps + 1
    starts = np.arange(first_start, last_start + 1, stride, dtype=np.int64)
    pairs = window_candidates(tracks, starts, run.version.window_steps)
    rng = np.random.default_rng([run.seed, 3])
    if ego == "interacting":
        for start, track, rule in interacting_pairs(simulation, pairs, rng, run.windows):
            yield make_window(simulation, start, track, rng, rule)
        return
    if len(pairs) > run.windows:
        chosen = np.sort(rng.choice(len(pairs), size=run.windows, replace=False))
        pairs = pairs[chosen]
    for start, track in pairs:
        yield make_window(simulation, int(start), int(track), rng)


def simulate_windows(run: SimulationRun, scratch: str | None = None, ego: str = "random") -> Iterator[Scenario | Skip]:
    """Work-item converter for ``write_cache``: one run -> its windows around egos of the policy
    ``ego`` (``interacting`` scripts episodes from ``run.warmup`` on); a failed run -> one Skip.
    Simulation files go to a temporary folder in ``scratch`` (``generate_benchmark``: the cache's
    work folder, which the next conversion empties if a SIGKILL left anything there)."""
    check_ego_policy(ego)
    script = EpisodeScript(begin=run.warmup) if ego == "interacting" else None
    try:
        simulation = simulate(run, scratch=scratch, script=script)
    except (SumoError, NetworkError) as error:
        yield Skip(run.name, f"{type(error).__name__}: {error}")
        return
    yield from cut_windows(simulation, ego)


# ----------------------------------------------------------------------------- benchmark


DEFAULT_TRAIN_WINDOWS = 20_000
DEFAULT_VAL_WINDOWS = 3_000
DEFAULT_TEST_WINDOWS = 3_000


# Stored per window (the loader reads at most these), nearest first; the agents per window they were
# chosen from are measured in docs/benchmarks.md
DEFAULT_MAX_AGENTS = 32
DEFAULT_MAX_POLYLINES = 128


def generate_benchmark(
    out_dir: str | os.PathLike,
    train_windows: int = DEFAULT_TRAIN_WINDOWS,
    val_windows: int = DEFAULT_VAL_WINDOWS,
    test_windows: int = DEFAULT_TEST_WINDOWS,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    networks: Sequence[NetworkSpec] = NETWORKS,
    windows_per_run: int = 1000,
    config: CacheConfig | None = None,
    ego: str = "random",
    version: str | BenchmarkVersion = V1,
) -> dict[str, CacheSummary]:
    """Simulate and write the SUMO benchmark: ``out_dir/{train,val,test}`` scenario caches.

    Each split's windows come from its own simulation runs (seeds from ``run_seed``); one run is one
    work item and one shard, so an interrupted call resumes run by run. ``ego`` is the ego policy
    (``random`` or ``interacting``, module docstring); a cache of another policy than ``random`` names
    it in its manifest's ``extra`` (and so never resumes into a folder of the other); so does a
    benchmark ``version`` other than ``v1`` (``rmp.data.sumo.versions``). Returns split -> summary.
    """
    check_ego_policy(ego)
    version = benchmark_version(version)
    out = Path(out_dir)
    sizes = {"train": train_windows, "val": val_windows, "test": test_windows}
    summaries: dict[str, CacheSummary] = {}
    for split, windows in sizes.items():
        if windows < 0:
            raise ValueError(f"{split}_windows must be >= 0, got {windows}")
        if windows == 0:
            continue
        runs = plan_runs(split, windows, seed, networks, windows_per_run, version=version)
        extra = {"seed": seed, "windows": windows, "networks": [spec.name for spec in networks]}
        if ego != "random":  # a random cache's plan stays the one it always was, so it still resumes
            extra["ego"] = ego
        if version != V1:  # likewise a v1 cache's
            extra["benchmark"] = version.name
        summary = write_cache(
            out / split,
            runs,
            functools.partial(simulate_windows, scratch=str(work_folder(out / split)), ego=ego),
            source=SOURCE,
            split=split,
            time_step=TIME_STEP,
            history_steps=version.history_steps,
            future_steps=version.future_steps,
            config=config or CacheConfig(max_agents=DEFAULT_MAX_AGENTS, max_polylines=DEFAULT_MAX_POLYLINES),
            items_per_shard=1,
            workers=workers,
            extra=extra,
            progress=progress,
        )
        if summary.count < windows:
            warnings.warn(f"SUMO benchmark {split}: {summary.count} of {windows} windows ({len(summary.skipped)} skipped)")
        summaries[split] = summary
    return summaries


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rmp data sumo OUT``."""
    parser.add_argument("out", type=Path, help="output folder (gets train/, val/, test/ caches)")
    parser.add_argument("--train-windows", type=int, default=DEFAULT_TRAIN_WINDOWS, help="training windows (default %(default)s)")
    parser.add_argument("--val-windows", type=int, default=DEFAULT_VAL_WINDOWS, help="validation windows (default %(default)s)")
    parser.add_argument("--test-windows", type=int, default=DEFAULT_TEST_WINDOWS, help="test windows (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; the same seed gives the same data")
    parser.add_argument("--workers", type=count_argument, default=2, help="simulations run in parallel")
    parser.add_argument("--max-agents", type=count_argument, default=DEFAULT_MAX_AGENTS,
                        help="agents stored per window, nearest first")
    parser.add_argument("--max-polylines", type=count_argument, default=DEFAULT_MAX_POLYLINES,
                        help="map polylines stored per window, nearest first")
    parser.add_argument("--networks", default=None,
                        help="comma-separated subset of the networks (default: all of " + ", ".join(spec.name for spec in NETWORKS) + ")")
    parser.add_argument("--ego", choices=EGO_POLICIES, default="random",
                        help="which vehicle a window is cut around: any vehicle (random, the default) or one that leads or "
                             "crosses a scored agent, with scripted braking, stops and lane changes (interacting)")
    parser.add_argument("--benchmark", choices=tuple(VERSIONS), default=V1.name,
                        help="benchmark version: v1 (the default: 2 s + 3 s, SUMO's default drivers) or v2 (2 s + 6 s, a "
                             "driver of its own per vehicle, twice the bicycles and pedestrians; docs/data.md)")
    parser.add_argument("--future-seconds", type=float, default=None,
                        help="the future of a window in seconds, in place of the version's (e.g. v2's drivers at v1's 3 s: "
                             "--benchmark v2 --future-seconds 3)")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def chosen_version(name: str, future_seconds: float | None = None) -> BenchmarkVersion:
    """The version ``name``, with its future replaced by ``future_seconds`` (whole steps of ``TIME_STEP``) where given."""
    version = benchmark_version(name)
    if future_seconds is None:
        return version
    steps = future_seconds / TIME_STEP
    if not steps >= 1 or abs(steps - round(steps)) > 1e-6:
        raise ValueError(f"--future-seconds must be a positive multiple of {TIME_STEP:g} s, got {future_seconds:g}")
    return dataclasses.replace(version, future_steps=int(round(steps)))


def run(args: argparse.Namespace) -> int:
    """Entry of ``rmp data sumo``: generate the benchmark and print a summary; 0 on success."""
    began = time.perf_counter()
    networks = NETWORKS
    if getattr(args, "networks", None):
        names = [name.strip() for name in args.networks.split(",") if name.strip()]
        unknown = sorted(set(names) - {spec.name for spec in NETWORKS})
        if unknown:
            raise ValueError(f"unknown SUMO networks {unknown}; choose from {[spec.name for spec in NETWORKS]}")
        networks = tuple(spec for spec in NETWORKS if spec.name in names)
    summaries = generate_benchmark(
        args.out,
        train_windows=args.train_windows,
        val_windows=args.val_windows,
        test_windows=args.test_windows,
        seed=args.seed,
        workers=args.workers,
        progress=not getattr(args, "no_progress", False),
        config=CacheConfig(max_agents=args.max_agents, max_polylines=args.max_polylines),
        networks=networks,
        ego=getattr(args, "ego", "random"),
        version=chosen_version(getattr(args, "benchmark", V1.name), getattr(args, "future_seconds", None)),
    )
    elapsed = time.perf_counter() - began
    total = sum(summary.count for summary in summaries.values())
    for split, summary in summaries.items():
        print(f"{split}: {summary.count} windows in {summary.shards} runs, {len(summary.skipped)} skipped -> {summary.path}")
        for skip in summary.skipped[:3]:
            print(f"  skipped {skip['item']}: {skip['reason'].splitlines()[0] if skip['reason'] else ''}")
    print(f"{total} windows in {elapsed:.1f} s ({total / max(elapsed, 1e-9):.0f} windows/s)")
    empty = [split for split, summary in summaries.items() if summary.count == 0]
    if empty:
        print(f"rmp: error: no windows in {empty}; see the skipped runs above", file=sys.stderr)
        return 1
    return 0
