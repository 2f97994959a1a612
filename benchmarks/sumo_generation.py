"""SUMO benchmark generation speed: windows per second and total time for a given size.

    python benchmarks/sumo_generation.py                          # the default size (20,000 / 3,000 / 3,000)
    python benchmarks/sumo_generation.py --train-windows 2000 --val-windows 300 --test-windows 300
    python benchmarks/sumo_generation.py --out data/sumo --keep   # keep the caches

Also times the stages of one training run (network + demand + SUMO, cutting windows, cache
encoding) so a slow stage is easy to spot. Without ``--out`` the caches go to a temporary folder
that is removed at the end.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from rmp.data import sumo
from rmp.data.cache import CacheConfig, Skip, encode


def stage_times(windows: int) -> None:
    """Seconds spent per stage on the first training run of the default plan."""
    run = sumo.plan_runs("train", sumo.DEFAULT_TRAIN_WINDOWS, seed=0)[0]
    run = sumo.SimulationRun(run.split, run.index, run.network, run.seed, run.duration, windows, run.warmup, run.stride)
    began = time.perf_counter()
    simulation = sumo.simulate(run)
    simulated = time.perf_counter()
    scenarios = [w for w in sumo.cut_windows(simulation) if not isinstance(w, Skip)]
    cut = time.perf_counter()
    config = CacheConfig()
    for scenario in scenarios:
        encode(scenario, config, sumo.WINDOW_STEPS)
    encoded = time.perf_counter()
    print(
        f"one run ({run.network.name}, {run.duration:.0f} s simulated, {len(simulation.tracks)} tracks, "
        f"{len(scenarios)} windows): simulate {simulated - began:.2f} s, cut {cut - simulated:.2f} s, "
        f"encode {encoded - cut:.2f} s ({1000 * (encoded - cut) / max(len(scenarios), 1):.1f} ms/window)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-windows", type=int, default=sumo.DEFAULT_TRAIN_WINDOWS)
    parser.add_argument("--val-windows", type=int, default=sumo.DEFAULT_VAL_WINDOWS)
    parser.add_argument("--test-windows", type=int, default=sumo.DEFAULT_TEST_WINDOWS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="output folder (default: a temporary one, removed)")
    parser.add_argument("--keep", action="store_true", help="keep the output folder")
    parser.add_argument("--stages", type=int, default=0, help="also time the stages of one run with this many windows")
    args = parser.parse_args()

    if args.stages:
        stage_times(args.stages)
    out = args.out or Path(tempfile.mkdtemp(prefix="rmp-sumo-bench-"))
    if any(out.glob("*/plan.json")):
        raise SystemExit(f"{out} already holds caches; a resumed run would not measure generation")
    began = time.perf_counter()
    try:
        summaries = sumo.generate_benchmark(
            out, args.train_windows, args.val_windows, args.test_windows, seed=args.seed, workers=args.workers
        )
        elapsed = time.perf_counter() - began
        total = sum(summary.count for summary in summaries.values())
        for split, summary in summaries.items():
            print(f"{split}: {summary.count} windows from {summary.shards} runs, {len(summary.skipped)} skipped")
        print(f"{total} windows in {elapsed:.1f} s with {args.workers} workers: {total / elapsed:.1f} windows/s")
    finally:
        if not args.keep and args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
