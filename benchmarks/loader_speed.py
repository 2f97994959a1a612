"""Loader throughput and memory: batches per second, and resident memory of a pass over a cache.

    python benchmarks/loader_speed.py                       # synthetic caches of 2,000 and 8,000 scenarios
    python benchmarks/loader_speed.py --cache data/sumo/train

Memory is the process's resident set size read from /proc after a full pass with no workers:
memory-mapped shards are paged in and out by the kernel, so it stays flat as the cache grows.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from rmp.data.cache import write_cache
from rmp.data.loader import ScenarioDataset, make_loader
from rmp.data.synthetic import convert_synthetic


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def anon_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon"):
            return int(line.split()[1]) / 1024
    return float("nan")


def measure(cache: Path, batch_size: int, workers: int, max_agents: int, max_polylines: int) -> None:
    dataset = ScenarioDataset(cache, max_agents, max_polylines)
    loader = make_loader(dataset, batch_size, shuffle=True, workers=workers)
    iterator = iter(loader)
    next(iterator)  # start the workers
    start, count = time.perf_counter(), 1
    for _ in iterator:
        count += 1
    seconds = time.perf_counter() - start
    before_rss, before_anon = rss_mib(), anon_mib()
    for _ in make_loader(dataset, batch_size, shuffle=True, workers=0):
        pass
    print(
        f"{cache}: {len(dataset)} scenarios, batch {batch_size}, {workers} workers: "
        f"{count / seconds:.1f} batches/s ({count * batch_size / seconds:.0f} scenes/s); "
        f"after a pass without workers: RSS {rss_mib():.0f} MiB (anonymous {anon_mib():.0f} MiB; "
        f"{rss_mib() - before_rss:+.0f} / {anon_mib() - before_anon:+.0f} MiB over the pass)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, action="append", help="cache folder(s); default: synthetic ones")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-agents", type=int, default=16)
    parser.add_argument("--max-polylines", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(1)
    caches = args.cache
    tmp = None
    if not caches:
        tmp = tempfile.TemporaryDirectory()
        caches = []
        for size in (2000, 8000):
            folder = Path(tmp.name) / f"synthetic_{size}"
            write_cache(folder, list(range(size)), convert_synthetic, source="synthetic", split="train", time_step=0.1,
                        history_steps=20, future_steps=30, items_per_shard=500, workers=2, progress=False)
            caches.append(folder)
    for cache in caches:
        measure(cache, args.batch_size, args.workers, args.max_agents, args.max_polylines)


if __name__ == "__main__":
    main()
