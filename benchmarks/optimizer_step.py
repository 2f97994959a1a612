"""The AdamW step on CPU: PyTorch's default loop over the tensors, ``foreach`` and ``fused``.

``rmp.training.modules.adamw_kernel`` makes training take the fused kernel where PyTorch has it
and Lightning allows it (plain precision; its mixed-precision plugin refuses gradient clipping
with a fused optimizer). This benchmark times one optimiser step of each kind on the parameters of
the AutoBots (CPU preset and paper size, random gradients) and the largest difference of the
weights from the loop's after 20 steps on the same gradients.

    python benchmarks/optimizer_step.py [--threads 2] [--repeats 30] [--json OUT]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autobot_speed import CPU_PRESET, PAPER, cpu_name  # noqa: E402

from rmp.models import create_model  # noqa: E402

KINDS = {"loop": dict(foreach=False), "foreach": dict(foreach=True), "fused": dict(fused=True)}


def measure(name: str, preset: str, repeats: int) -> dict:
    torch.manual_seed(0)
    network = create_model(name, **dict(PAPER, **(CPU_PRESET if preset == "cpu" else {})))
    gradients = [[torch.randn_like(p) for p in network.parameters()] for _ in range(4)]
    row: dict = {"model": name, "preset": preset, "tensors": sum(1 for _ in network.parameters()),
                 "parameters": sum(p.numel() for p in network.parameters())}
    final = {}
    for kind, options in KINDS.items():
        model = copy.deepcopy(network)
        params = list(model.parameters())
        optimizer = torch.optim.AdamW(params, lr=1e-3, eps=1e-4, weight_decay=0.01, **options)

        def step(index: int) -> None:
            for param, grad in zip(params, gradients[index % len(gradients)]):
                param.grad = grad
            optimizer.step()

        for index in range(20):  # the same 20 steps for every kind, then timed ones
            step(index)
        final[kind] = [p.detach().clone() for p in params]
        times = []
        for index in range(repeats):
            start = time.perf_counter()
            step(index)
            times.append(time.perf_counter() - start)
        row[f"{kind}_ms"] = 1e3 * min(times)
        row[f"{kind}_median_ms"] = 1e3 * statistics.median(times)
    for kind in ("foreach", "fused"):
        row[f"{kind}_max_abs_diff"] = max(float((a - b).abs().max()) for a, b in zip(final[kind], final["loop"]))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = [measure(name, preset, args.repeats) for preset in ("cpu", "paper") for name in ("autobot_ego", "autobot_joint")]
    print(f"{cpu_name()}, torch {torch.__version__}, {args.threads} threads; AdamW step, best / median ms")
    print(f"{'model':14s} {'preset':6s} {'tensors':>7s} {'params':>9s} {'loop':>13s} {'foreach':>13s} {'fused':>13s} {'fused max |dw|':>15s}")
    for r in rows:
        cells = " ".join(f"{r[k + '_ms']:5.1f} / {r[k + '_median_ms']:5.1f}" for k in KINDS)
        print(f"{r['model']:14s} {r['preset']:6s} {r['tensors']:7d} {r['parameters']:9d} {cells} {r['fused_max_abs_diff']:15.2e}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cpu": cpu_name(), "torch": torch.__version__, "threads": args.threads, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
