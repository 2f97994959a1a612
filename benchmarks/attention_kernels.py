"""Attention under autograd: the SDPA (flash) kernel against two batched matmuls, on this CPU.

``rmp.models.layers.attention.matmul_training`` picks the kernel that attention takes in training
(up to 64 keys): the matmuls on a CPU without AMX tiles, the SDPA kernel elsewhere. This benchmark
measures what that choice rests on: whole training steps (forward, AutoBots loss, backward; fp32)
of AutoBot-Joint and AutoBot-Ego, CPU preset and paper size, with each kernel, side by side in one
process (rounds alternate, so a noisy neighbour hits both; best and median reported). Attention
kernels timed alone rank differently from run to run on a shared virtual machine, so the choice is
read on whole steps.

    python benchmarks/attention_kernels.py [--threads 2] [--rounds 4] [--json reports/attention.json]

Both kernels compute the same function (``tests/models/test_layers.py`` checks outputs and
gradients); the table also prints the loss of each kernel on the same batch and weights.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autobot_speed import CPU_PRESET, PAPER, _timed, cpu_name, make_batch  # noqa: E402

from rmp.losses.autobot import AutoBotLoss  # noqa: E402
from rmp.models import create_model  # noqa: E402
from rmp.models.layers import attention  # noqa: E402
from rmp.training.config import native_bf16  # noqa: E402


def step_rows(rounds: int) -> list[dict[str, Any]]:
    rows = []
    for preset in ("cpu", "paper"):
        for name in ("autobot_joint", "autobot_ego"):
            config = dict(PAPER, **(CPU_PRESET if preset == "cpu" else {}))
            batch_size, polylines = (32, 64) if preset == "cpu" else (16, 100)
            torch.manual_seed(0)
            model = create_model(name, **config)
            batch = make_batch(batch_size, 8, 20, 30, polylines, 10, inputs="motion")
            steps = torch.arange(20, 50)
            target, target_mask = batch["agent_states"][:, :, steps, :2], batch["target_mask"][:, :, steps]
            loss_fn = AutoBotLoss()
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            model.train()
            losses: dict[bool, float] = {}

            def step(use_matmul: bool) -> None:
                attention.MATMUL_TRAINING = use_matmul
                torch.manual_seed(1)  # the same dropout masks for both kernels
                loss = loss_fn(model(batch, steps=steps), target, target_mask)["total"]
                losses.setdefault(use_matmul, float(loss.detach()))  # first call: same weights for both
                optimizer.zero_grad(set_to_none=True)
                loss.backward()

            times: dict[bool, list[float]] = {False: [], True: []}
            saved = attention.MATMUL_TRAINING
            try:
                for use_matmul in (False, True):
                    step(use_matmul)
                for _ in range(rounds):  # alternate the kernels, so a noisy neighbour hits both
                    for use_matmul in (False, True):
                        times[use_matmul] += _timed(lambda: step(use_matmul), warmup=0, repeats=2)
                optimizer.step()
            finally:
                attention.MATMUL_TRAINING = saved
            rows.append({
                "model": name, "preset": preset, "batch": batch_size,
                "flash_s": min(times[False]), "flash_median_s": statistics.median(times[False]),
                "matmul_s": min(times[True]), "matmul_median_s": statistics.median(times[True]),
                "loss_flash": losses[False], "loss_matmul": losses[True],
            })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cpu = cpu_name()
    print(f"CPU: {cpu}; bf16 native: {native_bf16()}; matmul_training picks: {attention.matmul_training(torch.device('cpu'))}")
    steps = step_rows(args.rounds)
    print("\n| training step, fp32 | flash s (best / median) | matmul s (best / median) | speed-up | loss flash / matmul |")
    print("| --- | --- | --- | --- | --- |")
    for row in steps:
        print(
            f"| {row['model']}, {row['preset']} (batch {row['batch']}) | {row['flash_s']:.3f} / {row['flash_median_s']:.3f} | "
            f"{row['matmul_s']:.3f} / {row['matmul_median_s']:.3f} | {row['flash_s'] / row['matmul_s']:.2f}x | "
            f"{row['loss_flash']:.6f} / {row['loss_matmul']:.6f} |"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as handle:
            json.dump({"cpu": cpu, "threads": args.threads, "steps": steps}, handle, indent=2)


if __name__ == "__main__":
    main()
