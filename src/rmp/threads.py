"""Thread defaults that survive a shared CPU.

PyTorch runs its CPU kernels on one OpenMP thread per core. When another process takes one of the
cores, every parallel region waits for the thread that lost its core, and by default the waiting
threads spin: with two threads on two cores and one busy neighbour, one-scene inference took 2.4-3.7x
its idle time (``benchmarks/autobot_speed.py --load N``, docs/benchmarks.md). Two defaults follow:

* ``set_wait_policy``: idle OpenMP threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``),
  so they give their core back to whoever needs it. OpenMP reads the variable once, when PyTorch is
  imported: the ``rmp`` command sets it first thing; a script that imports torch itself sets it in
  its own environment. An explicit ``OMP_WAIT_POLICY`` is left as it is.
* ``inference_threads``: a forward pass over a few scenes is a chain of small kernels, each too short
  to share well between cores, so it runs on one thread, which holds its idle latency beside busy
  neighbours; large batches (``rmp evaluate``, ``rmp predict`` over a split) keep every core.

``--threads N`` of the commands (and ``torch.set_num_threads``) overrides both counts.
"""

from __future__ import annotations

import os
import sys

# the batch (scenes per forward pass) up to which inference runs on one thread
SMALL_BATCH = 4
WAIT_POLICY = "PASSIVE"
DEFAULT_THREADS = 0  # torch's count, remembered before the first change


def set_wait_policy() -> bool:
    """``OMP_WAIT_POLICY=PASSIVE`` unless the environment names a policy. Returns whether it takes
    effect in this process: OpenMP reads it when torch is first imported."""
    os.environ.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)
    return "torch" not in sys.modules


def default_threads() -> int:
    """torch's own count: one thread per physical core (``torch.get_num_threads()`` before any change)."""
    import torch

    return DEFAULT_THREADS if DEFAULT_THREADS else torch.get_num_threads()


def inference_threads(scenes: int) -> int:
    """Threads for a forward pass over ``scenes`` scenes: 1 up to ``SMALL_BATCH``, else torch's default."""
    return 1 if scenes <= SMALL_BATCH else default_threads()


def training_threads() -> int:
    """Threads for a training process: torch's default, every physical core (with the passive wait
    policy a busy neighbour slows it by the share of the cores it takes, not by spinning threads)."""
    return default_threads()


def apply_inference_threads(requested: int | None, scenes: int) -> int:
    """Set torch's thread count for inference over batches of ``scenes``: ``requested`` if given
    (``--threads``), else ``inference_threads(scenes)``. Returns the count set."""
    import torch

    global DEFAULT_THREADS
    DEFAULT_THREADS = DEFAULT_THREADS or torch.get_num_threads()
    threads = requested or inference_threads(scenes)
    torch.set_num_threads(threads)
    return threads
