"""How far a pretraining mask's hidden cells are from what the network is shown.

    python benchmarks/mask_reach.py [--scenarios 2000] [--cache data/sumo/train] [--seed 0]

For each pretraining profile at 25 / 50 / 75 % and, for reference, the motion-prediction mask, over
``--scenarios`` synthetic scenarios (``rmp.data.synthetic.random_scenario``: 12 agents, 2 s history +
3 s future at 10 Hz, some tracks starting late or ending early) or the first rows of a cache split
(``--cache``), it prints, over the valid hidden cells of agents that keep a shown cell:

* ``mean reach``: the mean distance in steps from a hidden cell to the nearest shown cell of the
  same agent (before or after it);
* ``back reach``: the same to the nearest shown cell *before* it (the horizon of an extrapolation
  from the past), over the hidden cells that have one;
* ``20+ steps``: the share of those cells 20 or more steps from any shown cell of their agent;
* ``future``: the share of those cells in the future (step >= history_steps);

and over all valid cells: ``hidden`` (the realised share of valid cells hidden, against the nominal
ratio) and ``orphaned`` (the share of hidden valid cells whose agent has no shown cell at all: the
agent does not exist for the model, so those cells are never scored, whatever the target policy).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from rmp.masking import PROFILES, MaskConfig, Masker, last_shown_index, next_shown_index

RATIOS: tuple[float, ...] = (0.25, 0.5, 0.75)
FAR_STEPS = 20


def synthetic_batches(count: int, chunk: int) -> Iterator[tuple[dict[str, torch.Tensor], float]]:
    from rmp.data.synthetic import random_scenario

    for first in range(0, count, chunk):
        scenarios = [random_scenario(seed, num_polylines=1, points=2) for seed in range(first, min(count, first + chunk))]
        valid = torch.from_numpy(np.stack([s.valid for s in scenarios]))  # [B, N, T]
        batch = {
            "agent_states": torch.zeros(*valid.shape, 7),  # masks never read the states
            "agent_valid": valid,
            "index": torch.arange(first, first + len(scenarios), dtype=torch.int64),
            "history_steps": torch.tensor([s.history_steps for s in scenarios], dtype=torch.int64),
            "ego_index": torch.tensor([s.ego_index for s in scenarios], dtype=torch.int64),
        }
        yield batch, scenarios[0].time_step


def cache_batches(path: Path, count: int, chunk: int, max_agents: int) -> Iterator[tuple[dict[str, torch.Tensor], float]]:
    from rmp.data.loader import ScenarioDataset

    dataset = ScenarioDataset(path, max_agents=max_agents, max_polylines=1)
    count = min(count, len(dataset))
    for first in range(0, count, chunk):
        yield dataset.__getitems__(list(range(first, min(count, first + chunk)))), dataset.time_step


class Tally:
    """Sums over cells, so the figures are per cell over all scenarios (not a mean of per-scenario means)."""

    def __init__(self) -> None:
        self.valid = self.hidden = self.orphaned = self.reached = self.far = self.future = 0
        self.distance = self.back_distance = 0.0
        self.backed = 0

    def add(self, shown: torch.Tensor, valid: torch.Tensor, history_steps: torch.Tensor) -> None:
        """``shown`` (already ``& valid``), ``valid``: [B, N, T] bool; ``history_steps``: [B]."""
        num_steps = shown.shape[-1]
        steps = torch.arange(num_steps)
        hidden = valid & ~shown  # [B, N, T]
        has_shown = shown.any(dim=-1, keepdim=True)  # [B, N, 1]
        before, after = last_shown_index(shown), next_shown_index(shown)  # [B, N, T]
        far = num_steps + 1  # "no shown cell on this side"
        distance = torch.minimum(torch.where(before >= 0, steps - before, far), torch.where(after < num_steps, after - steps, far))
        counted = hidden & has_shown  # the reach of an agent with no shown cell is undefined
        future = steps[None, None] >= history_steps.reshape(-1, 1, 1)  # [B, 1, T]
        self.valid += int(valid.sum())
        self.hidden += int(hidden.sum())
        self.orphaned += int((hidden & ~has_shown).sum())
        self.reached += int(counted.sum())
        self.distance += float(distance[counted].to(torch.float64).sum())
        self.far += int((counted & (distance >= FAR_STEPS)).sum())
        self.future += int((counted & future).sum())
        backed = hidden & (before >= 0)
        self.backed += int(backed.sum())
        self.back_distance += float((steps - before)[backed].to(torch.float64).sum())

    def row(self) -> tuple[float, ...]:
        reached = max(self.reached, 1)
        return (self.hidden / max(self.valid, 1), self.distance / reached, self.back_distance / max(self.backed, 1),
                self.far / reached, self.future / reached, self.orphaned / max(self.hidden, 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=2000)
    parser.add_argument("--cache", type=Path, default=None, help="a cache split folder (default: synthetic scenarios)")
    parser.add_argument("--max-agents", type=int, default=16, help="agent rows per scenario read from --cache")
    parser.add_argument("--seed", type=int, default=0, help="the mask seed")
    parser.add_argument("--epoch", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=250, help="scenarios per batch")
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs = [(f"{profile} {round(100 * ratio)} %", MaskConfig(profile=profile, ratio=ratio)) for profile in PROFILES for ratio in RATIOS]
    configs.append(("motion prediction", MaskConfig(task="motion")))
    tallies = {name: Tally() for name, _ in configs}
    for batch, time_step in (cache_batches(args.cache, args.scenarios, args.chunk, args.max_agents) if args.cache
                             else synthetic_batches(args.scenarios, args.chunk)):
        for name, config in configs:
            shown = Masker(config, seed=args.seed, time_step=time_step).shown_mask(batch, args.epoch) & batch["agent_valid"]
            tallies[name].add(shown, batch["agent_valid"], batch["history_steps"])
    source = str(args.cache) if args.cache else "synthetic"
    grid = f"T = {batch['agent_valid'].shape[-1]} steps, history {int(batch['history_steps'][0])}, {time_step:g} s a step"
    print(f"{args.scenarios} scenarios ({source}; {grid}); long_patch {MaskConfig().long_patch_seconds} s, patchwise {MaskConfig().patch_seconds} s")
    print(f"{'mask':<20} {'hidden':>7} {'mean reach':>11} {'back reach':>11} {f'{FAR_STEPS}+ steps':>10} {'future':>7} {'orphaned':>9}")
    for name, _ in configs:
        hidden, reach, back, far, future, orphaned = tallies[name].row()
        print(f"{name:<20} {hidden:>7.1%} {reach:>11.2f} {back:>11.2f} {far:>10.2%} {future:>7.1%} {orphaned:>9.1%}")


if __name__ == "__main__":
    main()
