"""A pretraining validation batch of AutoBot-Ego, which decodes every row as its own ego: the real rows
only (packed, what ``agents="all"`` does) against every row with the padding ones (the rows path),
side by side in one process, interleaved rounds, each side's best; the outputs are checked equal.

    python benchmarks/pretrain_validation.py                          # data/sumo/val, CPU preset
    python benchmarks/pretrain_validation.py --cache data/sumo-pool/val --batches 4 --rounds 5

The CPU preset keeps 8 agents a scene: SUMO windows with fewer leave padding rows, which the packed
decoding skips. Run it on idle cores (nothing else training): the figure is a ratio of two timings.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from rmp.data.loader import ScenarioDataset, collate
from rmp.training.modules import STAGES
from rmp.training.config import load_config, to_dict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=Path("data/sumo/val"), help="a SUMO cache split")
    parser.add_argument("--batch", type=int, default=64, help="windows a batch (the SUMO configs' eval_batch_size)")
    parser.add_argument("--batches", type=int, default=3, help="distinct batches timed in each round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = to_dict(load_config(["sumo/autobot_ego/pretrain.yaml", "presets/cpu.yaml"]))
    data = config["data"]
    dataset = ScenarioDataset(args.cache, data["max_agents"], data["max_polylines"])
    module = STAGES["pretrain"](config, dataset.time_step, dataset.history_steps, dataset.future_steps).eval()
    step = max(1, len(dataset) // (args.batch * args.batches))  # batches spread over the split
    batches = []
    for index in range(args.batches):
        start = index * args.batch * step
        items = [dataset[i % len(dataset)] for i in range(start, start + args.batch)]
        batches.append(module.masker(collate(items), epoch=0))
    real = sum(int(b["agent_mask"].sum()) for b in batches) / sum(b["agent_mask"].numel() for b in batches)
    network = module.network
    rows = torch.arange(data["max_agents"]).expand(args.batch, -1)

    def run(batch, packed: bool):
        return network(batch, agents="all" if packed else rows)

    best = {True: float("inf"), False: float("inf")}
    with torch.inference_mode():
        for batch in batches:  # warm-up, and the two agree on the real rows
            packed, dense = run(batch, True), run(batch, False)
            known = batch["agent_mask"]
            gap = (packed["loc"].movedim(2, 1)[known] - dense["loc"].movedim(2, 1)[known]).abs().max().item()
            assert gap < 1e-4, f"packed and padded decoding differ by {gap} m"
        for _ in range(args.rounds):
            for packed in (False, True):
                start = time.perf_counter()
                for batch in batches:
                    run(batch, packed)
                best[packed] = min(best[packed], (time.perf_counter() - start) / len(batches))
    print(f"{args.cache}: {len(batches)} batches of {args.batch}, {data['max_agents']} rows a scene, {real:.0%} of them real; "
          f"{args.threads} threads, best of {args.rounds} rounds")
    print(f"every row (padding too): {1000 * best[False]:.0f} ms a batch")
    print(f"real rows only (packed): {1000 * best[True]:.0f} ms a batch ({best[False] / best[True]:.2f}x)")


if __name__ == "__main__":
    main()
