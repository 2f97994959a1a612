"""HiVT-64 / HiVT-128 speed on the 2-core CPU: training scenes/s and one-scene latency, fp32 and bf16.

Reference shapes (those of ``autobot_speed.py``): batch 16, 20 + 30 steps, 8 agents, 100 polylines
x 10 points, K = 6, 2 threads. Training is forward + ``HiVTLoss`` + backward + AdamW step. Each
configuration runs in a fresh process so its peak resident memory (``ru_maxrss``) is its own. The
inputs (``--inputs``), as in ``autobot_speed.py``:

* ``motion``   every future cell hidden, the 30 future steps decoded (fine-tuning, inference);
* ``pretrain`` half of the valid cells hidden at random, all 50 steps decoded (pretraining).

    python benchmarks/hivt_speed.py
    python benchmarks/hivt_speed.py --models hivt64 --dtypes fp32 --repeats 10
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
from typing import Any

import torch

from autobot_speed import _autocast, _timed, decoded_steps, make_batch  # the same scenes, masks and timing
from rmp.losses import create_loss
from rmp.models import create_model

THREADS = 2


def run_config(config: dict[str, Any]) -> dict[str, Any]:
    """One (model, mode, inputs, dtype) measurement; meant to run in its own process."""
    torch.set_num_threads(config["threads"])
    torch.manual_seed(0)
    model = create_model(config["model"], num_modes=6, dropout=0.1)
    loss_fn = create_loss("hivt")
    dtype, mode, inputs, shapes = config["dtype"], config["mode"], config["inputs"], config["shapes"]
    steps = decoded_steps(inputs, shapes["history"], shapes["future"])
    size = shapes["batch"] if mode == "train" else 1
    batch = make_batch(size, shapes["agents"], shapes["history"], shapes["future"], shapes["polylines"], shapes["points"], inputs=inputs)
    batch["history_steps"] = torch.full((size,), shapes["history"], dtype=torch.int64)
    if mode == "train":
        columns = slice(None) if steps is None else steps
        target = batch["agent_states"][:, :, columns, :2]  # [B, N, T', 2]
        target_mask = batch["target_mask"][:, :, columns]  # [B, N, T']
        optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
        model.train()

        def step() -> None:
            with _autocast(dtype):
                output = model(batch, steps=steps)
            terms = loss_fn(output, target, target_mask)
            optimizer.zero_grad(set_to_none=True)
            terms["total"].backward()
            optimizer.step()

    else:
        model.eval()

        def step() -> None:
            with torch.inference_mode(), _autocast(dtype):
                model(batch, steps=steps)

    times = _timed(step, config["warmup"], config["repeats"])
    best = min(times)
    return {
        "model": config["model"],
        "parameters": sum(p.numel() for p in model.parameters()),
        "mode": mode,
        "inputs": inputs,
        "dtype": dtype,
        "best_s": best,
        "median_s": statistics.median(times),
        "scenes_per_s": size / best,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _child(config: dict[str, Any], queue: Any) -> None:
    try:
        queue.put(run_config(config))
    except BaseException as error:  # report instead of leaving the parent waiting
        queue.put({"error": f"{type(error).__name__}: {error}"})
        raise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["hivt64", "hivt128"], choices=["hivt64", "hivt128"])
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--repeats", type=int, default=8, help="timed steps per configuration (the best is reported)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--inputs", nargs="+", default=["motion", "pretrain"], choices=["motion", "pretrain"])
    parser.add_argument("--modes", nargs="+", default=["infer", "train"], choices=["infer", "train"])
    parser.add_argument("--threads", type=int, default=THREADS, help="intra-op threads (2: the reference machine's cores)")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    shapes = dict(batch=args.batch, agents=8, history=20, future=30, polylines=100, points=10)
    context = mp.get_context("spawn")
    results: list[dict[str, Any]] = []
    print(f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())} ({os.cpu_count()} CPUs, {args.threads} threads); best of {args.repeats}", flush=True)
    for name in args.models:
        for dtype in args.dtypes:
            for mode, inputs in [(mode, inputs) for mode in args.modes for inputs in args.inputs]:
                config = dict(
                    model=name, shapes=shapes, dtype=dtype, mode=mode, inputs=inputs, warmup=args.warmup, repeats=args.repeats,
                    threads=args.threads,
                )  # fmt: skip
                queue = context.Queue()
                process = context.Process(target=_child, args=(config, queue))
                process.start()
                result = queue.get()
                process.join()
                if "error" in result:
                    raise RuntimeError(f"{name} {dtype} {mode} {inputs} failed: {result['error']}")
                results.append(result)
                if mode == "train":
                    line = f"train {result['scenes_per_s']:6.2f} scenes/s (batch {args.batch}: {result['best_s'] * 1e3:7.1f} ms best, {result['median_s'] * 1e3:7.1f} median)"
                else:
                    line = f"infer {result['best_s'] * 1e3:6.1f} ms / scene (best; median {result['median_s'] * 1e3:6.1f} ms)"
                decoded = "future steps" if inputs == "motion" else "all steps"
                print(
                    f"{name} ({result['parameters'] / 1e6:.2f} M) {dtype} {inputs:8s} ({decoded:12s})  {line}  peak RSS {result['peak_rss_mib']:.0f} MiB",
                    flush=True,
                )
    print(f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())}", flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
