"""AutoBot-Joint speed on the 2-core CPU: training scenes/s, one-scene latency, FLOP/s, peak memory.

Reference shapes: batch 16, 20 + 30 steps, 8 agents, 100 polylines x 10 points, d=128, 2 + 2
blocks, 16 heads, K=6. Targets, in fp32: one-scene motion-prediction inference <= 25 ms (the
official AutoBots code takes about 75 ms) and training >= 4.5 scenes/s (forward + loss + backward +
Adam step). Each configuration runs in a fresh process so its peak resident memory (``ru_maxrss``)
is its own. The inputs (``--inputs``):

* ``motion``   every future cell hidden (``rmp.masking.motion_mask``), the 30 future steps decoded:
               the fine-tuned model at inference (the headline latency) and fine-tuning training.
* ``pretrain`` half of the valid cells hidden at random, all 50 steps decoded: pretraining.

    python benchmarks/autobot_speed.py                      # fp32 and bf16, joint
    python benchmarks/autobot_speed.py --model autobot_ego --dtypes fp32 --repeats 10
    python benchmarks/autobot_speed.py --num-heads 4          # same parameters, head dim 32
    python benchmarks/autobot_speed.py --tuned-malloc        # glibc keeps freed memory (fewer page faults)
    python benchmarks/autobot_speed.py --preset cpu          # the CPU-scale preset the demo trains (configs/presets/cpu.yaml)
    python benchmarks/autobot_speed.py --modes infer --load 2 --threads 1   # latency with 2 busy competitors
    python benchmarks/autobot_speed.py --json new.json --compare results/speed/autobot_joint_before.json
    python benchmarks/autobot_speed.py --modes infer --inputs motion --dtypes fp32 --export --aoti --threads auto

``--load N`` starts N busy competitor processes (each spins one core in pure Python) for the whole
run, as a planner stack shares the CPU; ``--compare`` prints each figure's ratio to the same
configuration in an earlier ``--json`` file.

FLOPs are counted with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, plus a formula for the
CPU flash-attention kernel, which the counter does not know); they are the FLOPs *executed*, so the
block-diagonal zeros of packed social attention count. The peak is a large ``torch.mm``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, register_flop_formula, sdpa_backward_flop_count, sdpa_flop_count

from rmp.data.synthetic import random_scenario
from rmp.losses import AutoBotLoss
from rmp.masking import apply_mask, loss_target, motion_mask
from rmp.models import create_model
from rmp.models.autobot import body_to, gather_rows
from rmp.scenario import normalize
from rmp.training.config import native_bf16

THREADS = 2  # default; --threads
TARGET_LATENCY_MS = 25.0
OFFICIAL_LATENCY_MS = 75.0  # the official AutoBots implementation on this machine, for comparison
TARGET_SCENES_PER_S = 4.5
# glibc's default gives freed memory back to the kernel as soon as the top of the heap is free, so
# every forward pass page-faults its activations in again; these keep it (``--tuned-malloc``)
TUNED_MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(2**32), "MALLOC_TRIM_THRESHOLD_": str(2**32)}


def _register_cpu_attention_flops() -> None:
    try:
        @register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
        def _forward(query, key, value, *args, out_shape=None, **kwargs) -> int:
            return sdpa_flop_count(query, key, value)

        @register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward)
        def _backward(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
            return sdpa_backward_flop_count(grad_out, query, key, value)
    except (AttributeError, RuntimeError, ValueError):  # already registered, or a torch without the op
        pass


def make_batch(
    batch_size: int, agents: int, history: int, future: int, polylines: int, points: int, seed: int = 0, inputs: str = "pretrain"
) -> dict[str, torch.Tensor]:
    """Synthetic scenes in the loader's format: ``inputs="pretrain"`` shows half of the valid cells at
    random, ``"motion"`` the valid history cells (every future cell hidden)."""
    scenes = [normalize(random_scenario(seed + i, agents, history, future, num_polylines=polylines, points=points)) for i in range(batch_size)]
    states = torch.from_numpy(np.stack([s.states for s in scenes]))
    valid = torch.from_numpy(np.stack([s.valid for s in scenes]))
    if inputs == "motion":
        mask = motion_mask(torch.full((batch_size,), history), agents, history + future)
    else:
        mask = torch.rand(valid.shape, generator=torch.Generator().manual_seed(seed)) < 0.5
    shown, input_states = apply_mask(states, valid, mask)
    return {
        "agent_states": states,
        "agent_valid": valid,
        "agent_mask": valid.any(-1),
        "agent_type": torch.from_numpy(np.stack([s.agent_type for s in scenes])).long(),
        "map_points": torch.from_numpy(np.stack([s.map_points for s in scenes])),
        "map_valid": torch.from_numpy(np.stack([s.map_valid for s in scenes])),
        "map_type": torch.from_numpy(np.stack([s.map_type for s in scenes])).long(),
        "shown": shown,
        "input_states": input_states,
        "target_mask": loss_target(valid, shown, "hidden"),
    }


def decoded_steps(inputs: str, history: int, future: int) -> torch.Tensor | None:
    """The steps the model decodes for an input kind: the future for ``motion``, all for ``pretrain``."""
    return torch.arange(history, history + future) if inputs == "motion" else None


def _timed(step: Callable[[], Any], warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return times


def _autocast(dtype: str):
    """bf16: autocast (training and inference); bf16-body: the weights themselves cast by
    ``rmp.models.autobot.body_to`` (inference only), so no autocast."""
    return torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else nullcontext()


def run_config(config: dict[str, Any]) -> dict[str, Any]:
    """One (mode, dtype) measurement; meant to run in its own process."""
    threads = config.get("threads", THREADS)
    if threads == "auto":  # the library's own policy, as rmp predict applies it
        from rmp.threads import inference_threads, training_threads

        threads = inference_threads(1) if config["mode"] == "infer" else training_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    _register_cpu_attention_flops()
    model = create_model(config["model"], **config["model_config"])
    if config["dtype"] == "bf16-body":
        body_to(model, torch.bfloat16)
    loss_fn = AutoBotLoss()
    dtype, mode, inputs = config["dtype"], config["mode"], config["inputs"]
    shapes = config["shapes"]
    steps = decoded_steps(inputs, shapes["history"], shapes["future"])
    # AutoBot-Ego pretraining decodes rows as their own egos: every row, or decode_rows random ones
    agents: Any = None
    if inputs == "pretrain" and config["model"] == "autobot_ego":
        agents = "all"
    if mode == "train":
        batch = make_batch(shapes["batch"], shapes["agents"], shapes["history"], shapes["future"], shapes["polylines"], shapes["points"], inputs=inputs)
        columns = slice(None) if steps is None else steps
        target = batch["agent_states"][:, :, columns, :2]  # [B, N, T', 2], the decoded steps
        target_mask = batch["target_mask"][:, :, columns]  # [B, N, T']
        if agents == "all" and config.get("decode_rows"):
            agents = torch.rand(batch["agent_mask"].shape).argsort(dim=1)[:, : config["decode_rows"]]  # [B, R]
            target, target_mask = gather_rows(target, agents), gather_rows(target_mask, agents)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        model.train()

        def step() -> None:
            with _autocast(dtype):
                output = model(batch, steps=steps, agents=agents)
            terms = loss_fn(output, target, target_mask)
            optimizer.zero_grad(set_to_none=True)
            terms["total"].backward()
            optimizer.step()

        def counted() -> None:
            with _autocast(dtype):
                output = model(batch, steps=steps, agents=agents)
            loss_fn(output, target, target_mask)["total"].backward()

        scenes = shapes["batch"]
    else:
        batch = make_batch(1, shapes["agents"], shapes["history"], shapes["future"], shapes["polylines"], shapes["points"], inputs=inputs)
        model.eval()

        network = torch.compile(model) if config.get("compiled") else model  # inductor, fixed shapes

        def step() -> None:
            with torch.inference_mode(), _autocast(dtype):
                network(batch, steps=steps)

        def counted() -> None:  # grad mode on: the counter's module hooks fail without autograd
            with _autocast(dtype):
                model(batch, steps=steps)

        if config.get("exported"):  # the rmp export program (motion inputs, fp32); "aoti": rmp export --compile's
            import tempfile

            from rmp.export import MotionPredictor, compile_program, predictor_inputs

            predictor = MotionPredictor(model, shapes["history"], shapes["future"]).eval()
            example = predictor_inputs(batch, shapes["history"])
            with torch.no_grad():
                exported = torch.export.export(predictor, example, strict=False)
            program = exported.module()
            if config["exported"] == "aoti":
                package = Path(tempfile.mkdtemp()) / "model.pt2"
                start, threads = time.perf_counter(), torch.get_num_threads()
                # compiled as rmp export compiles it, with torch's default threads: kernels compiled under
                # one thread are serial for good, the others follow torch.set_num_threads when they run
                torch.set_num_threads(THREADS)
                failure, difference = compile_program(exported, package, predictor, [example])
                torch.set_num_threads(threads)
                if failure:
                    raise RuntimeError(failure)
                print(f"  AOTInductor: compiled in {time.perf_counter() - start:.0f} s, max difference to eager {difference:.2g} m", flush=True)
                program = torch._inductor.aoti_load_package(str(package))

            def step() -> None:
                with torch.inference_mode():
                    program(*example)

        scenes = 1
    times = _timed(step, config["warmup"], config["repeats"])
    with FlopCounterMode(display=False) as counter:
        counted()
    flops = counter.get_total_flops()
    best = min(times)
    return {
        "model": config["model"],
        "mode": mode,
        "inputs": inputs,
        "dtype": dtype + {None: "", False: "", True: "-export", "aoti": "-aoti"}[config.get("exported")] + ("-compile" if config.get("compiled") and mode == "infer" and not config.get("exported") else ""),
        "best_s": best,
        "median_s": statistics.median(times),
        "scenes_per_s": scenes / best,
        "flops": flops,
        "flops_per_s": flops / best,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def matmul_peak(dtype: str, size: int = 2048, repeats: int = 10, threads: int = THREADS) -> float:
    torch.set_num_threads(threads)
    kind = torch.bfloat16 if dtype == "bf16" else torch.float32
    a, b = torch.randn(size, size, dtype=kind), torch.randn(size, size, dtype=kind)
    best = min(_timed(lambda: a @ b, 3, repeats))
    return 2 * size**3 / best


def _child(config: dict[str, Any], queue: Any) -> None:
    try:
        queue.put(run_config(config))
    except BaseException as error:  # report instead of leaving the parent waiting
        queue.put({"error": f"{type(error).__name__}: {error}"})
        raise


def _spin() -> None:
    """A busy competitor: one core's worth of pure-Python work until killed."""
    count = 0
    while True:
        count += 1


# the CPU-scale preset (configs/presets/cpu.yaml): model and scene sizes
# the paper-size AutoBot (the SUMO model.yaml) and configs/presets/cpu.yaml's changes to it
PAPER = dict(hidden_dim=128, num_encoder_blocks=2, num_decoder_blocks=2, num_heads=16, feedforward_dim=384, dropout=0.1, num_modes=6)
CPU_PRESET = dict(hidden_dim=64, num_heads=4, feedforward_dim=192, temporal_layers=1, dropout=0.0)


def _key(result: dict[str, Any]) -> tuple:
    return (result["model"], result.get("preset", "paper"), result["mode"], result["inputs"], result["dtype"], result.get("threads", THREADS))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="autobot_joint", choices=["autobot_joint", "autobot_ego"])
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16", "bf16-body"],
                        help="bf16: autocast; bf16-body: weights cast to bf16 except the position layers (inference only)")
    parser.add_argument("--repeats", type=int, default=8, help="timed steps per configuration (the best is reported)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--num-heads", type=int, default=16, help="16 is the paper's; head dim 8 is slow in the CPU kernel")
    parser.add_argument("--inputs", nargs="+", default=["motion", "pretrain"], choices=["motion", "pretrain"])
    parser.add_argument("--modes", nargs="+", default=["infer", "train"], choices=["infer", "train"])
    parser.add_argument("--tuned-malloc", action="store_true", help="run the measurements with " + " ".join(f"{k}={v}" for k, v in TUNED_MALLOC.items()))
    parser.add_argument("--preset", default="paper", choices=["paper", "cpu"], help="cpu: configs/presets/cpu.yaml (d=64, 4 heads, batch 32, 64 polylines)")
    parser.add_argument("--threads", default=str(THREADS),
                        help="torch threads of the measured process, or auto: rmp.threads' policy (and its OpenMP wait policy)")
    parser.add_argument("--omp-wait", choices=["active", "passive", "default"], default=None,
                        help="OMP_WAIT_POLICY of the measured processes (default: auto's policy with --threads auto, "
                             "else the environment's)")
    parser.add_argument("--load", type=int, default=0, help="busy competitor processes running during the measurements")
    parser.add_argument("--export", action="store_true", help="also time the rmp export program (fp32, motion inputs)")
    parser.add_argument("--compile", action="store_true", help="inference through torch.compile (inductor; compiled once before timing)")
    parser.add_argument("--aoti", action="store_true",
                        help="also time the rmp export --compile program (AOTInductor; fp32, motion inputs; about a minute to compile)")
    parser.add_argument("--decode-rows", type=int, default=None,
                        help="AutoBot-Ego pretraining input: rows decoded per scene (pretrain.decode_rows; default every row)")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--compare", help="an earlier --json file: print each figure's ratio to it")
    args = parser.parse_args()
    if args.threads != "auto":
        if not args.threads.isdigit() or int(args.threads) < 1:
            parser.error(f"--threads must be auto or >= 1, got {args.threads!r}")
        args.threads = int(args.threads)
    if args.load < 0:
        parser.error("--load must be >= 0")
    if args.omp_wait is None and args.threads == "auto":
        from rmp.threads import set_wait_policy  # what `rmp` sets before torch starts

        set_wait_policy()
    elif args.omp_wait in ("active", "passive"):  # read by libgomp when each spawned child imports torch
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait.upper()
    elif args.omp_wait == "default":
        os.environ.pop("OMP_WAIT_POLICY", None)
    if args.tuned_malloc:  # read by glibc when each spawned child starts
        os.environ.update(TUNED_MALLOC)
    shapes = dict(batch=args.batch, agents=8, history=20, future=30, polylines=100, points=10)
    model_config = dict(PAPER, num_heads=args.num_heads)
    if args.preset == "cpu":
        model_config.update(CPU_PRESET)
        shapes.update(batch=32 if args.batch == 16 else args.batch, polylines=64)
    before = {}
    if args.compare:
        with open(args.compare) as handle:
            before = {_key(result): result for result in json.load(handle)}
    context = mp.get_context("spawn")
    competitors = [context.Process(target=_spin, daemon=True) for _ in range(args.load)]
    for competitor in competitors:
        competitor.start()
    try:
        results = _measure(args, shapes, model_config, context, before)
    finally:
        for competitor in competitors:
            competitor.kill()
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), so figures say which machine made them."""
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


def _measure(args: argparse.Namespace, shapes: dict, model_config: dict, context: Any, before: dict) -> list[dict[str, Any]]:
    results: list[dict[str, Any]] = []
    machine = {"cpu": cpu_name(), "native_bf16": native_bf16("cpu")}
    print(f"CPU: {machine['cpu']}; bf16 matrix units (AMX): {'yes' if machine['native_bf16'] else 'no (bf16 is emulated: slow)'}", flush=True)
    print(
        f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())} ({os.cpu_count()} CPUs, {args.threads} threads,"
        f" OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')},"
        f" {args.load} busy competitors); {args.preset} preset; best of {args.repeats}",
        flush=True,
    )
    for dtype in args.dtypes:
        # emulated bf16 (no AMX) runs a 2048^3 product at ~0.3 GFLOP/s (a minute each): measure it smaller
        emulated = dtype.startswith("bf16") and not machine["native_bf16"]
        peak = matmul_peak("bf16" if dtype.startswith("bf16") else dtype, size=512 if emulated else 2048,
                           repeats=2 if emulated else 10, threads=THREADS if args.threads == "auto" else args.threads)
        modes = [mode for mode in args.modes if not (dtype == "bf16-body" and mode == "train")]  # inference only
        runs = [(mode, inputs, False) for mode in modes for inputs in args.inputs]
        if args.export and dtype == "fp32" and "infer" in args.modes and "motion" in args.inputs:
            runs.append(("infer", "motion", True))
        if args.aoti and dtype == "fp32" and "infer" in args.modes and "motion" in args.inputs:
            runs.append(("infer", "motion", "aoti"))
        for mode, inputs, exported in runs:
            config = dict(exported=exported, compiled=args.compile,
                model=args.model, model_config=model_config, shapes=shapes, dtype=dtype, mode=mode, inputs=inputs,
                warmup=args.warmup, repeats=args.repeats, threads=args.threads, decode_rows=args.decode_rows,
            )  # fmt: skip
            queue = context.Queue()
            process = context.Process(target=_child, args=(config, queue))
            process.start()
            result = queue.get()
            process.join()
            if "error" in result:
                raise RuntimeError(f"{dtype} {mode} failed: {result['error']}")
            result.update(matmul_peak_flops_per_s=peak, preset=args.preset, threads=args.threads, load=args.load, decode_rows=args.decode_rows,
                          omp_wait_policy=os.environ.get("OMP_WAIT_POLICY", "unset"), **machine)
            results.append(result)
            if mode == "train":
                line = f"train {result['scenes_per_s']:6.2f} scenes/s (step {result['best_s'] * 1e3:7.1f} ms best, {result['median_s'] * 1e3:7.1f} median)"
                verdict = f"target >= {TARGET_SCENES_PER_S} scenes/s"
            else:
                line = f"infer {result['best_s'] * 1e3:6.1f} ms / scene (best; median {result['median_s'] * 1e3:6.1f} ms)      "
                verdict = f"target <= {TARGET_LATENCY_MS:.0f} ms" + (f", official {OFFICIAL_LATENCY_MS:.0f} ms" if inputs == "motion" else "")
            decoded = "future steps" if inputs == "motion" else "all steps"
            print(
                f"{args.model} {args.preset} {result['dtype']:11s} {inputs:8s} ({decoded:12s})  {line}  {result['flops'] / 1e9:6.1f} GFLOP"
                f"  {result['flops_per_s'] / 1e9:6.1f} GFLOP/s = {100 * result['flops_per_s'] / peak:4.1f}% of mm peak {peak / 1e9:.0f}"
                f"  peak RSS {result['peak_rss_mib']:.0f} MiB  [{verdict}]" + _ratio(result, before),
                flush=True,
            )
    print(f"load average {' '.join(f'{value:.2f}' for value in os.getloadavg())}", flush=True)
    return results


def _ratio(result: dict[str, Any], before: dict) -> str:
    """`` x2.10 vs before`` (speed-up: > 1 is faster) when the same configuration was measured before."""
    old = before.get(_key(result))
    return "" if old is None else f"  x{old['best_s'] / result['best_s']:.2f} vs --compare"


if __name__ == "__main__":
    main()
