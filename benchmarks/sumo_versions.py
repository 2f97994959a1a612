"""What the SUMO benchmark versions hold: the same statistics of two data roots side by side.

    python benchmarks/sumo_versions.py                          # data/sumo (v1) against data/sumo_v2 (v2), test split
    python benchmarks/sumo_versions.py --roots data/sumo data/sumo_v2 --split val --windows 1000

Reads the caches as the models do and prints, per root: the horizon, agents and scored agents per
window (as stored, at most 32), the agent types among the scored agents, and how far the scored
agents and the focal agent (the one AutoBot-Ego predicts) leave constant velocity from their last
history cell (the stored velocity there, the simulator's own), at 3 s and at the root's horizon:
median and 90th percentile of the final displacement error, and the share beyond 2 m. A harder benchmark should move the tail (turns,
braking, lane changes, other drivers' styles), not only the median.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rmp.data.cache import ScenarioCache
from rmp.scenario import VX, VY, AgentType


def statistics(root: Path, split: str, limit: int | None) -> dict[str, object]:
    cache = ScenarioCache(root / split)
    count = len(cache) if limit is None else min(limit, len(cache))
    history, future, step = cache.history_steps, cache.future_steps, cache.time_step
    at_3s = int(round(3.0 / step)) - 1  # future index of 3 s
    agents, scored_counts, types, errors_3s, errors_end, focal_3s, focal_end = [], [], [], [], [], [], []
    for index in range(count):
        row = cache[index]
        valid, states = np.asarray(row["valid"]), np.asarray(row["states"], dtype=np.float64)
        scored = np.asarray(row["scored"]) & valid.any(axis=1)
        agents.append(int(valid.any(axis=1).sum()))
        scored_counts.append(int(scored.sum()))
        types += [int(t) for t in np.asarray(row["agent_type"])[scored]]
        last = states[scored, history - 1]  # [S, F]
        seconds = (np.arange(future) + 1) * step
        extrapolated = last[:, None, :2] + seconds[None, :, None] * last[:, None, [VX, VY]]
        error = np.linalg.norm(states[scored, history:, :2] - extrapolated, axis=-1)  # [S, future]
        ok = valid[scored, history:]
        errors_3s += list(error[:, at_3s][ok[:, at_3s]])
        errors_end += list(error[:, -1][ok[:, -1]])
        focal = int(np.flatnonzero(scored).tolist().index(int(row["focal_index"]))) if scored[int(row["focal_index"])] else None
        if focal is not None and ok[focal, -1]:
            focal_3s.append(error[focal, at_3s])
            focal_end.append(error[focal, -1])
    errors_3s, errors_end = np.array(errors_3s), np.array(errors_end)
    names = {int(t): t.name.lower() for t in AgentType}
    mix = {names.get(t, str(t)): share for t, share in zip(*np.unique(types, return_counts=True))}
    total = max(1, sum(mix.values()))
    return {
        "windows": count, "horizon_s": future * step, "history_s": history * step,
        "agents": float(np.mean(agents)), "scored": float(np.mean(scored_counts)),
        "mix": {k: v / total for k, v in mix.items()},
        "cv_3s": _summary(errors_3s), "cv_end": _summary(errors_end),
        "focal_3s": _summary(np.array(focal_3s)), "focal_end": _summary(np.array(focal_end)),
    }


def _summary(errors: np.ndarray) -> tuple[float, float, float]:
    """(median, 90th percentile, share beyond 2 m) of final errors in metres."""
    return float(np.median(errors)), float(np.percentile(errors, 90)), float((errors > 2.0).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--roots", nargs="+", type=Path, default=[Path("data/sumo"), Path("data/sumo_v2")])
    parser.add_argument("--split", default="test")
    parser.add_argument("--windows", type=int, default=None, help="the first N windows of each root (default: all)")
    args = parser.parse_args()
    for root in args.roots:
        s = statistics(root, args.split, args.windows)
        mix = ", ".join(f"{name} {100 * share:.1f} %" for name, share in sorted(s["mix"].items(), key=lambda kv: -kv[1]))
        print(f"{root} ({args.split}, {s['windows']} windows): {s['history_s']:g} s history + {s['horizon_s']:g} s future; "
              f"{s['agents']:.1f} agents, {s['scored']:.1f} scored a window ({mix})")
        horizons = [("3 s", "3s")] + ([(f"{s['horizon_s']:g} s", "end")] if s["horizon_s"] > 3.0 + 1e-9 else [])
        for who, key in (("scored agents", "cv"), ("focal agent", "focal")):
            for label, suffix in horizons:
                median, p90, beyond = s[f"{key}_{suffix}"]
                print(f"  constant velocity (stored), {who}, final error at {label}: median {median:.2f} m, "
                      f"90th percentile {p90:.2f} m, beyond 2 m {100 * beyond:.1f} %")


if __name__ == "__main__":
    main()
