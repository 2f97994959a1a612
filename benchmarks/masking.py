"""Time to draw and apply masks for one training batch.

    python benchmarks/masking.py [--repeats 50] [--threads 1] [--device cpu]

Reports the median milliseconds of one ``Masker(batch, epoch)`` call (draw the mask, combine with
validity, blank hidden cells, build the loss target) for each profile and task, at the two batch
shapes of the training configs (B=32, N=16, T=50 and B=16, N=8, T=50). A training step is of the
order of 100 ms or more, so a mask must stay around a millisecond.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from rmp.masking import PROFILES, MaskConfig, Masker

SHAPES: tuple[tuple[int, int, int], ...] = ((32, 16, 50), (16, 8, 50))


def make_batch(batch_size: int, num_agents: int, num_steps: int, device: str) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    valid = torch.rand(batch_size, num_agents, num_steps, generator=generator) > 0.2
    return {
        "agent_states": torch.randn(batch_size, num_agents, num_steps, 7, generator=generator).to(device),
        "agent_valid": valid.to(device),
        "ego_index": torch.ones(batch_size, dtype=torch.int64, device=device),
        "history_steps": torch.full((batch_size,), 20, dtype=torch.int64, device=device),
        "index": torch.randint(0, 200_000, (batch_size,), generator=generator).to(device),
        "visibility": torch.randint(0, 3, (batch_size, num_agents, num_steps), generator=generator, dtype=torch.int8).to(device),
    }


def time_call(masker: Masker, batch: dict[str, torch.Tensor], repeats: int, device: str) -> float:
    """Median milliseconds of one call, after a warm-up; each call uses a new epoch (a new draw)."""
    for epoch in range(3):
        masker(batch, epoch)
    timings = []
    for epoch in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        masker(batch, epoch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        timings.append((time.perf_counter() - start) * 1e3)
    return statistics.median(timings)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    configs = [(f"pretrain/{p} 50%", MaskConfig(profile=p, ratio=0.5)) for p in PROFILES]
    configs += [(task, MaskConfig(task=task)) for task in ("motion", "conditional", "occlusion")]
    configs.append(("patchwise + ego shown", MaskConfig(profile="patchwise", ratio=0.5, always_show_ego=True)))
    header = "mask".ljust(24) + "".join(f"B={b} N={n} T={t}".rjust(20) for b, n, t in SHAPES)
    print(f"torch {torch.__version__}, device {args.device}, {torch.get_num_threads()} thread(s), median of {args.repeats}")
    print(header + "   (ms per batch)")
    batches = [make_batch(b, n, t, args.device) for b, n, t in SHAPES]
    for name, config in configs:
        masker = Masker(config, seed=0, time_step=0.1)
        cells = [f"{time_call(masker, batch, args.repeats, args.device):.3f}".rjust(20) for batch in batches]
        print(name.ljust(24) + "".join(cells))


if __name__ == "__main__":
    main()
