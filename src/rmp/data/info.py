"""``rmp data info``: what a cache holds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from rmp.data.cache import MANIFEST, ScenarioCache
from rmp.scenario import AgentType, PolylineType


def cache_statistics(cache: ScenarioCache) -> dict[str, Any]:
    """Counts and histograms over a whole cache, one shard in memory at a time."""
    t = cache.num_steps
    type_counts = np.zeros(len(AgentType), np.int64)
    map_counts = np.zeros(len(PolylineType), np.int64)
    track_lengths = np.zeros(t + 1, np.int64)
    agents_per_scene: list[np.ndarray] = []
    scored = 0
    for arrays in cache.shard_arrays():
        valid = np.asarray(arrays["valid"])
        present = valid.any(axis=2)
        types = np.asarray(arrays["agent_type"])[present]
        type_counts += np.bincount(types.astype(np.int64), minlength=len(AgentType))[: len(AgentType)]
        track_lengths += np.bincount(valid.sum(axis=2)[present], minlength=t + 1)
        agents_per_scene.append(present.sum(axis=1))
        scored += int(np.asarray(arrays["scored"]).sum())
        kinds = np.asarray(arrays["map_type"])
        map_counts += np.bincount(kinds[kinds >= 0].astype(np.int64), minlength=len(PolylineType))[: len(PolylineType)]
    per_scene = np.concatenate(agents_per_scene) if agents_per_scene else np.zeros(0, np.int64)
    return {
        "path": str(cache.path),
        "source": cache.manifest["source"],
        "split": cache.manifest["split"],
        "scenarios": len(cache),
        "skipped": cache.manifest["num_skipped"],
        "time_step_s": cache.time_step,
        "history_steps": cache.history_steps,
        "future_steps": cache.future_steps,
        "agents": int(per_scene.sum()),
        "agents_per_scenario": {
            "mean": float(per_scene.mean()) if len(per_scene) else 0.0,
            "max": int(per_scene.max()) if len(per_scene) else 0,
            "cap": cache.config.max_agents,
        },
        "scored_agents": scored,
        "agent_types": {kind.name.lower(): int(type_counts[kind]) for kind in AgentType},
        "track_length_histogram": {str(length): int(count) for length, count in enumerate(track_lengths) if count},
        "polyline_types": {kind.name.lower(): int(map_counts[kind]) for kind in PolylineType},
        "arrays": cache.arrays,
        "notes": int(cache.manifest.get("num_notes", 0)),
        "note_examples": list(cache.manifest.get("notes", []))[:5],
        "horizon_rules": cache.manifest.get("extra", {}).get("horizon_rules", {}),
        "scenario_lengths": cache.manifest.get("extra", {}).get("scenario_lengths", {}),
        "split_of": cache.manifest.get("extra", {}).get("split_of", ""),
    }


def _bar(count: int, total: int, width: int = 40) -> str:
    return "#" * max(1 if count else 0, round(width * count / max(total, 1)))


def format_statistics(stats: dict[str, Any], bins: int = 10) -> str:
    lines = [
        f"{stats['path']}: {stats['source']} / {stats['split']}",
        f"  scenarios {stats['scenarios']} (skipped at conversion: {stats['skipped']})",
        f"  horizons  {stats['history_steps']} history + {stats['future_steps']} future steps at {stats['time_step_s']} s",
        f"  agents    {stats['agents']} ({stats['agents_per_scenario']['mean']:.1f} per scenario, max {stats['agents_per_scenario']['max']}, cap {stats['agents_per_scenario']['cap']}), scored {stats['scored_agents']}",
        "  agent types:",
    ]
    total = max(stats["agents"], 1)
    for name, count in stats["agent_types"].items():
        lines.append(f"    {name:<12}{count:>9}  {_bar(count, total)}")
    lines.append("  track length (valid steps):")
    hist = {int(k): v for k, v in stats["track_length_histogram"].items()}
    steps = stats["history_steps"] + stats["future_steps"]
    edges = np.linspace(0, steps, bins + 1).round().astype(int)
    for lo, hi in zip(edges[:-1], edges[1:]):
        count = sum(v for k, v in hist.items() if lo < k <= hi or (lo == 0 and k == 0))
        lines.append(f"    {lo + 1:>3}-{hi:<3}    {count:>9}  {_bar(count, total)}")
    lines.append("  map polylines: " + ", ".join(f"{k} {v}" for k, v in stats["polyline_types"].items()))
    if stats.get("horizon_rules"):
        lines.append(f"  'now' found by: {stats['horizon_rules']}; source lengths (steps): {stats['scenario_lengths']}")
    if stats.get("split_of"):
        lines.append(f"  split from {stats['split_of']}")
    if stats.get("notes"):
        lines.append(f"  {stats['notes']} reader notes (corrections), e.g.:")
        lines += [f"    {note}" for note in stats["note_examples"]]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="a cache folder, or a root holding train/val/test caches")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    folders = [args.path] if (args.path / MANIFEST).exists() else sorted(p.parent for p in args.path.glob(f"*/{MANIFEST}"))
    if not folders:
        raise FileNotFoundError(f"{args.path}: no cache here (no {MANIFEST}, nor in its sub-folders)")
    stats = [cache_statistics(ScenarioCache(folder)) for folder in folders]
    if args.json:
        print(json.dumps(stats if len(stats) > 1 else stats[0], indent=2))
    else:
        print("\n\n".join(format_statistics(s) for s in stats))
    return 0
