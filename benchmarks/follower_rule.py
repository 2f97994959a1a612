"""The map-free follower rule against the simulator's lanes, on a SUMO ``--ego interacting`` root.

    python benchmarks/follower_rule.py data/sumo-interacting               # the test split, 32 agents a window
    python benchmarks/follower_rule.py data/sumo-interacting --max-agents 8

The conditional study scores the ego's in-lane followers apart from the rest. SUMO knows who follows
whom in lane (``follows_ego``, from lane ids and lane positions); a real dataset does not, so its
caches get ``rmp.evaluation.conditional.geometric_followers``, a rule on the boxes alone. This scores
that rule against SUMO's labels over every non-ego agent seen at the last history step: the labelled
followers, the rule's, the agents both call followers, precision, recall, and the same per what chose
the ego (leader or crossing). A rule that agrees with the simulator here gives the real datasets a
followers subset that means what SUMO's means.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from rmp.data.loader import ScenarioDataset, make_loader
from rmp.evaluation.conditional import geometric_followers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="data root with a SUMO cache whose windows store follows_ego (--ego interacting)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-agents", type=int, default=32, help="agents read a window, nearest first (the CPU preset: 8)")
    args = parser.parse_args()
    dataset = ScenarioDataset(args.root / args.split, args.max_agents, 8)
    counts: dict[str, list[int]] = {}  # set -> [labelled, ruled, both, candidates]
    for batch in make_loader(dataset, 256, shuffle=False):
        if "follows_ego" not in batch:
            raise SystemExit(f"{args.root / args.split}: no follows_ego stored; simulate with rmp data sumo ... --ego interacting")
        ego = batch["ego_index"]
        rule = geometric_followers(batch["agent_states"], batch["agent_valid"], batch["agent_type"], ego, batch["history_steps"])
        rows = torch.arange(len(ego))
        now = batch["history_steps"] - 1
        candidates = batch["agent_valid"][rows, :, now] & batch["agent_mask"]
        candidates[rows, ego] = False
        truth = batch["follows_ego"] & candidates
        rule = rule & candidates
        groups = {"all": torch.ones(len(ego), dtype=torch.bool)}
        if "ego_rule" in batch:
            from rmp.data.sumo import EGO_RULES

            groups.update({f"ego: {name}": batch["ego_rule"] == code for code, name in enumerate(EGO_RULES)})
        for name, chosen in groups.items():
            part = counts.setdefault(name, [0, 0, 0, 0])
            part[0] += int(truth[chosen].sum())
            part[1] += int(rule[chosen].sum())
            part[2] += int((truth & rule)[chosen].sum())
            part[3] += int(candidates[chosen].sum())
    print(f"{args.root / args.split}: {len(dataset):,} windows, {args.max_agents} agents a window")
    print(f"{'set':<16} {'candidates':>10} {'SUMO':>7} {'rule':>7} {'both':>7} {'precision':>9} {'recall':>7}")
    for name, (labelled, ruled, both, candidates) in counts.items():
        if candidates == 0:
            continue
        precision = both / ruled if ruled else float("nan")
        recall = both / labelled if labelled else float("nan")
        print(f"{name:<16} {candidates:>10,} {labelled:>7,} {ruled:>7,} {both:>7,} {precision:>9.3f} {recall:>7.3f}")


if __name__ == "__main__":
    main()
