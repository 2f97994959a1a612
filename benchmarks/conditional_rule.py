"""Can the data carry conditional prediction? A learning-free check on a SUMO data root.

    python benchmarks/conditional_rule.py data/sumo-interacting            # the test split
    python benchmarks/conditional_rule.py data/sumo --split val --lag 0.5

Before a study measures what the ego's plan is worth to a model, this checks that the plan is worth
something at all: every agent is predicted by constant velocity from its history, and a rule that
knows the ego's true future (what conditional prediction is given) moves each in-lane follower of the
ego by the ego's own deviation from constant velocity, ``--lag`` seconds later (a follower brakes
when its leader does, a little after). Printed per agent set (the conditional set, the ego's
followers, the agents whose future path passes within 10 m of the ego's, both together): the agents,
constant velocity's ADE and FDE, the rule's, and the change. If the rule cannot beat constant
velocity on the followers, no model can be expected to gain from the plan there either.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from rmp.baselines import constant_velocity
from rmp.data.loader import ScenarioDataset, make_loader
from rmp.evaluation.conditional import NEAR_PATH, path_distance


def errors(prediction: torch.Tensor, truth: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ADE and FDE per agent [B, N] over its valid future steps."""
    distance = torch.linalg.vector_norm(prediction - truth, dim=-1).masked_fill(~valid, 0.0)
    ade = distance.sum(-1) / valid.sum(-1).clamp(min=1)
    steps = torch.arange(valid.shape[-1])
    last = torch.where(valid, steps, -1).amax(-1).clamp(min=0)
    return ade, distance.gather(-1, last[..., None]).squeeze(-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="data root with a SUMO cache (follows_ego stored: --ego interacting)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--lag", type=float, default=0.5, help="seconds after the ego a follower copies its deviation")
    parser.add_argument("--max-agents", type=int, default=32)
    args = parser.parse_args()
    dataset = ScenarioDataset(args.root / args.split, args.max_agents, 8)
    h, f, dt = dataset.history_steps, dataset.future_steps, dataset.time_step
    lag = int(round(args.lag / dt))
    sums: dict[str, list[float]] = {}
    followers_known = False
    for batch in make_loader(dataset, 128, shuffle=False):
        cv = constant_velocity(batch, f, dt)[:, 0]  # [B, N, Tf, 2]
        truth, valid = batch["agent_states"][:, :, h:, :2], batch["agent_valid"][:, :, h:]
        ego = batch["ego_index"]
        rows = torch.arange(len(ego))
        deviation = (truth - cv)[rows, ego] * valid[rows, ego][..., None]  # [B, Tf, 2]: the ego's plan beyond constant velocity
        shifted = torch.cat([deviation.new_zeros(len(ego), lag, 2), deviation[:, : f - lag]], dim=1) if lag else deviation
        followers = batch.get("follows_ego", torch.zeros_like(batch["scored"]))
        followers_known = followers_known or "follows_ego" in batch
        rule = cv + shifted[:, None] * followers[..., None, None]
        base = batch["scored"] & valid.any(-1) & batch["agent_valid"][:, :, :h].any(-1) & (ego != 0)[:, None]
        base[rows, ego] = False
        near = path_distance(truth, valid, ego) <= NEAR_PATH
        sets = {"all": base, "followers": base & followers, "near_path": base & near, "influenced": base & (followers | near)}
        cv_ade, cv_fde = errors(cv, truth, valid)
        rule_ade, rule_fde = errors(rule, truth, valid)
        for name, chosen in sets.items():
            totals = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0, 0.0])
            for i, value in enumerate((cv_ade, cv_fde, rule_ade, rule_fde)):
                totals[i] += float(value[chosen].sum())
            totals[4] += int(chosen.sum())
    print(f"{args.root / args.split}: {len(dataset)} windows; followers {'stored' if followers_known else 'NOT stored (random egos?)'}; "
          f"the rule: followers copy the ego's deviation from constant velocity {args.lag:g} s later")
    print(f"{'agents':<12} {'count':>7} {'CV ADE':>8} {'CV FDE':>8} {'rule ADE':>9} {'rule FDE':>9} {'ADE change':>11}")
    for name, (ca, cf, ra, rf, n) in sums.items():
        if n == 0:
            print(f"{name:<12} {0:>7}")
            continue
        print(f"{name:<12} {int(n):>7} {ca / n:>8.3f} {cf / n:>8.3f} {ra / n:>9.3f} {rf / n:>9.3f} {100 * (ra - ca) / ca:>+10.1f}%")


if __name__ == "__main__":
    main()
