"""How much of a conditional model's gain does the ego's plan carry? A counterfactual evaluation.

    python benchmarks/plan_sensitivity.py CONDITIONAL.ckpt data/sumo-interacting [--motion MOTION.ckpt]

The conditional checkpoint is scored on the study's agent sets (``rmp.evaluation.conditional``) twice:
given the ego's true future, and given constant velocity from the ego's last history cell in its place
(``constant_velocity_plan``: the ego's row alone changes, the agent sets and truths stay). A model that
reads the plan scores its followers worse under the counterfactual; one that ignores it scores the
same. ``--motion``: a motion checkpoint of the same recipe on the same agents, for the gain the plan
should carry. Printed per subset: agents and minADE_6 (nuScenes convention) of each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rmp.evaluation.conditional import SUBSETS, evaluate_conditional_subsets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a conditional-task checkpoint")
    parser.add_argument("root", type=Path, help="data root (the conditional study's: data/sumo-interacting)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--motion", type=Path, default=None, help="a motion-task checkpoint of the same recipe")
    args = parser.parse_args()
    columns = {"true plan": evaluate_conditional_subsets(args.checkpoint, args.root, args.split),
               "constant-velocity plan": evaluate_conditional_subsets(args.checkpoint, args.root, args.split, plan="constant_velocity")}
    if args.motion is not None:
        columns["motion model"] = evaluate_conditional_subsets(args.motion, args.root, args.split)
    reference = next(iter(columns.values()))["constant_velocity"]["shown_cells"]
    print(f"{args.checkpoint} on {args.root / args.split}: minADE_6 (nuScenes convention)")
    print(f"{'subset':<12} {'agents':>7} " + " ".join(f"{name:>22}" for name in columns) + f" {'constant velocity':>18}")
    for subset in SUBSETS:
        count = columns["true plan"]["subsets"][subset]["nuscenes"].get("num_agents", 0)
        figures = [result["subsets"][subset]["nuscenes"].get("min_ade", float("nan")) for result in columns.values()]
        print(f"{subset:<12} {count:>7,} " + " ".join(f"{value:>22.3f}" for value in figures)
              + f" {reference[subset]['nuscenes'].get('min_ade', float('nan')):>18.3f}")


if __name__ == "__main__":
    main()
