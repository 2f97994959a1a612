"""How much a SUMO window's ego matters to the agents scored around it, for both ego policies.

    python benchmarks/sumo_ego.py                         # 400 test windows per policy, all networks
    python benchmarks/sumo_ego.py --windows 600 --seed 1 --workers 2
    python benchmarks/sumo_ego.py --networks grid,rilsa --windows 60
    python benchmarks/sumo_ego.py --windows 600 --min-span 0    # 5 windows per start, as a full-size split

Simulates the test split of a small benchmark once per policy (``random``, ``interacting``; the
same plan of runs and seeds) and stores each window as the cache would (``rmp.data.cache.encode``:
the 32 agents nearest the focal one, its scored flags), then prints side by side, over the scored
agents other than the ego:

* the distance from the ego at the last history step (median and quartiles, metres);
* the share that follow the ego in lane within 30 m then (SUMO's lanes, ``follows_ego``);
* the ego's deviation from constant velocity at 3 s (median, share over 1 m), per window;
* the share of scored agents in windows whose ego deviates by more than 1 m, and of those that also
  follow that ego;
* which rule chose the egos and the scripted episodes among them.

The follower relation needs the lanes of the simulation, which caches do not store, so the script
simulates instead of reading a data root.
"""

from __future__ import annotations

import argparse
import collections
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from rmp.data import sumo
from rmp.data.cache import CacheConfig, Skip, encode
from rmp.data.sumo.egos import constant_velocity_error

DEVIATION = 1.0  # metres at 3 s: an ego "whose plan departs from constant velocity"


def measure_run(run: sumo.SimulationRun, ego: str) -> list[dict[str, Any]]:
    """Per window of one run: the scored agents' distances to the ego and follower flags, the ego's
    deviation from constant velocity, the rule and episode that chose it."""
    config = CacheConfig(max_agents=sumo.DEFAULT_MAX_AGENTS, max_polylines=sumo.DEFAULT_MAX_POLYLINES)
    windows = []
    for scenario in sumo.simulate_windows(run, ego=ego):
        if isinstance(scenario, Skip):
            continue
        follows_by_id = dict(zip(scenario.track_ids.tolist(), scenario.metadata["follows_ego"].tolist()))
        row = encode(scenario, config, sumo.WINDOW_STEPS)
        ego_index, last = int(row["ego_index"]), sumo.HISTORY_STEPS - 1
        scored = np.asarray(row["scored"], bool).copy()
        scored[ego_index] = False
        agents = np.flatnonzero(scored)
        xy = np.asarray(row["states"][:, last, :2], dtype=np.float64)
        windows.append({
            "distance": np.linalg.norm(xy[agents] - xy[ego_index], axis=1),
            "follows": np.array([follows_by_id[str(row["track_ids"][agent])] for agent in agents], dtype=bool),
            "deviation": constant_velocity_error(row["states"], ego_index, sumo.HISTORY_STEPS, sumo.TIME_STEP),
            "rule": scenario.metadata["ego_rule"],
            "episode": scenario.metadata["ego_episode"],
        })  # fmt: skip
    return windows


def summarize(windows: list[dict[str, Any]]) -> dict[str, str]:
    distance = np.concatenate([np.zeros(0)] + [w["distance"] for w in windows])  # [scored agents]
    follows = np.concatenate([np.zeros(0, bool)] + [w["follows"] for w in windows])
    deviation = np.array([w["deviation"] for w in windows])  # [windows]
    deviating = np.concatenate([np.zeros(0, bool)] + [np.full(len(w["distance"]), w["deviation"] > DEVIATION) for w in windows])
    rules = collections.Counter(w["rule"] for w in windows)
    episodes = collections.Counter(w["episode"] or "none" for w in windows)

    def share(mask: np.ndarray) -> str:
        return f"{100 * mask.mean():.1f} %" if len(mask) else "-"

    quartiles = np.percentile(distance, [25, 50, 75]) if len(distance) else [np.nan] * 3
    return {
        "windows": f"{len(windows)}",
        "scored agents (not the ego)": f"{len(distance)}",
        "distance to the ego, median (m)": f"{quartiles[1]:.1f}",
        "distance to the ego, quartiles (m)": f"{quartiles[0]:.1f} - {quartiles[2]:.1f}",
        "follow the ego in lane within 30 m": share(follows),
        "ego deviation from CV at 3 s, median (m)": f"{np.median(deviation):.2f}" if len(deviation) else "-",
        "egos deviating > 1 m": share(deviation > DEVIATION),
        "scored agents of an ego deviating > 1 m": share(deviating),
        "  ... that also follow it in lane": share(deviating & follows),
        "ego rules": ", ".join(f"{rule} {count}" for rule, count in sorted(rules.items())),
        "ego episodes": ", ".join(f"{kind} {count}" for kind, count in sorted(episodes.items())),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--windows", type=int, default=400, help="test windows per policy")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="simulation runs in parallel")
    parser.add_argument("--networks", default=None, help="comma-separated subset of the networks (default: all)")
    parser.add_argument("--min-span", type=float, default=60.0,
                        help="seconds of window starts per run at least (plan_runs; 0: %d windows per start, as the "
                             "3,000 test windows of the default benchmark have)" % sumo.EGOS_PER_START)
    args = parser.parse_args()
    networks = sumo.NETWORKS
    if args.networks:
        names = [name.strip() for name in args.networks.split(",") if name.strip()]
        unknown = sorted(set(names) - {spec.name for spec in sumo.NETWORKS})
        if unknown:
            raise SystemExit(f"unknown SUMO networks {unknown}; choose from {[spec.name for spec in sumo.NETWORKS]}")
        networks = tuple(spec for spec in sumo.NETWORKS if spec.name in names)
    runs = sumo.plan_runs("test", args.windows, args.seed, networks, min_span=args.min_span)
    columns = {}
    for ego in sumo.EGO_POLICIES:
        began = time.perf_counter()
        with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
            windows = [w for result in pool.map(measure_run, runs, [ego] * len(runs)) for w in result]
        columns[ego] = summarize(windows)
        print(f"{ego}: {len(windows)} windows from {len(runs)} runs in {time.perf_counter() - began:.0f} s", flush=True)
    starts = sum(round((run.duration - run.warmup - sumo.WINDOW_STEPS * sumo.TIME_STEP) / run.stride) + 1 for run in runs)
    print(f"\ntest split, seed {args.seed}, {len(runs)} runs, about {args.windows / max(starts, 1):.1f} windows per start; "
          f"networks {', '.join(spec.name for spec in networks)}")
    width = max(len(key) for key in columns["random"])
    print(f"{'':{width}}  {'random':>22}  {'interacting':>22}")
    for key in columns["random"]:
        print(f"{key:{width}}  {columns['random'][key]:>22}  {columns['interacting'][key]:>22}")


if __name__ == "__main__":
    main()
