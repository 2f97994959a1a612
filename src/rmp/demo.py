"""``rmp demo``: the whole study on a machine with no dataset, in about 13 minutes on 2 idle CPU cores.

1. simulate a small SUMO benchmark (train / val / test from different simulation runs) into a folder
   of its preset's (``DATA_FOLDERS``), or reuse the one there when its manifests match the preset;
2. pretrain AutoBot-Ego (or ``--model autobot_joint``) with 75 % pointwise random masks over history
   and future;
3. fine-tune the pretrained encoder for motion prediction;
4. train the same model on the same task from scratch, for the steps of pretraining + fine-tuning
   together (equal steps x batch);
5. evaluate both and constant velocity on the test split, print the comparison and its verdict and
   write a report folder.

Budgets are steps, not minutes, so a loaded machine takes longer but trains the same runs and
reaches the same verdict as an idle one.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

from rmp.evaluation.evaluate import evaluate_checkpoint
from rmp.evaluation.scoring import format_table
from rmp.training.commands import fit
from rmp.training.config import load_config, to_dict

log = logging.getLogger(__name__)

# The CPU-scale preset (configs/presets/cpu.yaml: d = 64, 4 heads, 8 agents, 64 polylines) learns
# within the demo's minutes on 2 cores; the paper-size networks need hours there.
BATCH_SIZE, VAL_CHECK_INTERVAL = 32, 100  # a validation every 100 training batches of 32 windows
DEMO_COMMON = [
    f"data.batch_size={BATCH_SIZE}", "data.eval_batch_size=64", "trainer.log_every_n_steps=10",
    f"trainer.val_check_interval={VAL_CHECK_INTERVAL}", "trainer.check_val_every_n_epoch=null", "trainer.limit_val_batches=5",
]
DEMO_MODELS = ("autobot_ego", "autobot_joint")
PRESETS = {
    # name: (train, val, test windows, pretrain steps, fine-tune steps, SUMO networks); the scratch
    # baseline trains for pretrain + fine-tune steps of the same batch: RMP's total budget
    "default": (6000, 600, 1000, 300, 500, None),  # None: every network of rmp.data.sumo.NETWORKS
    "tiny": (60, 20, 20, 4, 4, ("grid",)),
}
# a benchmark folder per preset: the tiny demo's 60 windows never stand in for the full demo's 6,000
DATA_FOLDERS = {"default": Path("data/sumo-demo"), "tiny": Path("data/sumo-demo-tiny")}


def reused_benchmark(data: Path, windows: dict[str, int], seed: int, networks: list[str], preset: str) -> bool:
    """Whether ``data`` holds, finished, the benchmark this demo simulates (``windows``: split -> windows
    asked for; ``seed``; SUMO ``networks`` by name), as its manifests record them. False when a split
    is not finished yet (``generate_benchmark`` makes or resumes it); a ``UsageError`` naming what
    differs when a finished split was simulated otherwise (another preset, seed or ``--train-windows``)."""
    from rmp.cli import UsageError
    from rmp.data.cache import MANIFEST, ScenarioCache

    differences, finished = [], 0
    for split, wanted in windows.items():
        if not (data / split / MANIFEST).exists():
            continue
        finished += 1
        extra = ScenarioCache(data / split).manifest.get("extra", {})
        for key, value in (("windows", wanted), ("seed", seed), ("networks", networks)):
            if extra.get(key) != value:
                differences.append(f"{split} {key} {extra.get(key, 'not recorded')} (this demo: {value})")
    if differences:
        what = ", ".join(differences) if len(differences) <= 3 else ", ".join(differences[:3]) + f" and {len(differences) - 3} more"
        raise UsageError(f"{data}: holds another SUMO benchmark than the {preset} demo simulates ({what}); pass "
                         f"--data A_NEW_FOLDER, or delete {data} to simulate it again")
    return finished == len(windows)


def run_demo(
    out: Path,
    data: Path | None = None,
    preset: str = "default",
    seed: int = 0,
    workers: int = 2,
    train_windows: int | None = None,
    pretrain_steps: int | None = None,
    finetune_steps: int | None = None,
    extra_overrides: list[str] | None = None,
    model: str = "autobot_ego",
) -> dict[str, Any]:
    from rmp.data.cache import ScenarioCache
    from rmp.data.sumo import NETWORKS, generate_benchmark

    train_n, val_n, test_n, pre_steps, fine_steps, names = PRESETS[preset]
    networks = [spec for spec in NETWORKS if names is None or spec.name in names]
    train_n = train_windows or train_n
    pre_steps = pretrain_steps if pretrain_steps is not None else pre_steps
    fine_steps = finetune_steps if finetune_steps is not None else fine_steps
    for flag, steps in (("--pretrain-steps", pre_steps), ("--finetune-steps", fine_steps)):
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"{flag} must be a whole number of steps >= 1, got {steps!r}")
    data = Path(data) if data is not None else DATA_FOLDERS[preset]
    windows = {"train": train_n, "val": val_n, "test": test_n}
    # before the report folder is touched: a refused benchmark leaves the earlier report as it was
    reused = reused_benchmark(data, windows, seed, [spec.name for spec in networks], preset)
    out.mkdir(parents=True, exist_ok=True)
    _clear_previous(out)
    timings: dict[str, float] = {}

    start = time.perf_counter()
    if not reused:
        generate_benchmark(data, train_windows=train_n, val_windows=val_n, test_windows=test_n, seed=seed, workers=workers,
                           networks=networks, progress=preset != "tiny")
    timings["simulate_s"] = time.perf_counter() - start

    if model not in DEMO_MODELS:
        raise ValueError(f"--model must be one of {DEMO_MODELS}, got {model!r}")
    # step budgets: no time limit, enough epochs for the steps (a small --train-windows has few batches an epoch)
    common = DEMO_COMMON + [f"data.root={data}", f"seed={seed}", f"data.workers={min(workers, 2)}", "trainer.max_time=null",
                            "trainer.max_epochs=100000"] + (extra_overrides or [])
    if preset == "tiny":
        # one batch an epoch: log every step, or Lightning warns that the epoch is shorter than its interval
        common += ["trainer.enable_progress_bar=false", "data.workers=0", "trainer.log_every_n_steps=1"]
    if len(ScenarioCache(data / "train")) // BATCH_SIZE < VAL_CHECK_INTERVAL:
        # fewer training batches than one validation interval (the tiny preset, a small --train-windows):
        # Lightning refuses such a val_check_interval, so validate after every epoch instead
        common += ["trainer.val_check_interval=null", "trainer.check_val_every_n_epoch=1"]
    base = f"sumo/{model}"
    preset_file = "presets/cpu.yaml"
    pre = fit(load_config([f"{base}/pretrain.yaml", preset_file], common + [f"run_dir={out}/pretrain", f"trainer.max_steps={pre_steps}"]))
    timings["pretrain_s"] = pre["train_seconds"]
    tuned_config = load_config([f"{base}/finetune.yaml", preset_file], common + [
        f"run_dir={out}/finetune", f"trainer.max_steps={fine_steps}", f"finetune.pretrained={pre['best']}",
        "trainer.enable_model_summary=false",  # one summary per demo: the pretraining run's
        # the pretrained encoder and map encoder, a fresh decoder (the configs' default): transferring the
        # pretraining decoder too was worse in the seeded motion study (docs/results/motion.md)
    ])
    tuned = fit(tuned_config)
    timings["finetune_s"] = tuned["train_seconds"]
    # RMP's total budget: the scratch baseline gets the pretraining steps too (steps x batch)
    scratch = fit(load_config([f"{base}/scratch.yaml", preset_file],
                              common + [f"run_dir={out}/scratch", f"trainer.max_steps={pre_steps + fine_steps}",
                                        "trainer.enable_model_summary=false"]))
    timings["scratch_s"] = scratch["train_seconds"]

    results = {}
    for name, run in (("finetuned (RMP)", tuned), ("scratch", scratch)):
        # the last state: the cosine schedule ends at its lowest learning rate with the budget
        results[name] = evaluate_checkpoint(run["last"], data, "test")
    table_rows = {name: {**r["metrics"]} for name, r in results.items()}
    constant = _constant_velocity_row(to_dict(tuned_config), data)
    table_rows["constant velocity (K=1)"] = constant
    keys = ["min_ade", "min_fde", "mr", "brier_min_fde", "joint_min_ade", "joint_min_fde", "joint_mr", "joint_brier_min_fde",
            "num_agents"]
    keys = [k for k in keys if any(k in row for row in table_rows.values())]
    table = format_table(table_rows, keys)
    verdict = demo_verdict(results["finetuned (RMP)"]["metrics"], results["scratch"]["metrics"], constant)
    report = {
        "preset": preset, "seed": seed, "data": str(data), "timings": timings,
        "budget": {"unit": "steps", "batch_size": BATCH_SIZE, "pretrain": pre_steps, "finetune": fine_steps,
                   "scratch": pre_steps + fine_steps},
        "runs": {"pretrain": pre, "finetune": tuned, "scratch": scratch},
        "test": results, "constant_velocity": constant, "verdict": verdict,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "comparison.txt").write_text(table + "\n")
    _figures(out, data, tuned["last"], scratch["last"])
    print(f"\nTest split of {data} ({results['scratch']['scenarios']} scenarios), "
          f"{results['scratch']['convention']} convention, K={results['scratch'].get('k', 6)}:")
    print(table)
    print("\n" + verdict["text"])
    print("\ntimes: " + ", ".join(f"{k} {v:.0f}s" for k, v in timings.items()))
    print(f"report: {out}")
    return report


# what the seeded studies found, said beside every demo's own numbers (docs/results.md has the tables)
STUDIES_FOUND = (
    "The seeded studies (docs/results.md) found random-mask pretraining tying or trailing scratch for motion "
    "prediction on this benchmark, at matched steps and to each one's plateau; with only 200 labelled windows and "
    "a 100,000-window pool to pretrain on, it is 2.6 % ahead of scratch on minADE (three seeds, within noise) and "
    "behind on miss rate (docs/results/label_scarce.md). It came out clearly ahead only where histories are really "
    "missing and the model is AutoBot's published head, which reads positions directly (docs/results/occlusion_hard.md)."
)


def demo_verdict(tuned: dict[str, float], scratch: dict[str, float], constant: dict[str, float]) -> dict[str, Any]:
    """The demo's verdict from its test metrics: RMP + fine-tuning against scratch (relative minADE_K,
    negative: RMP better), each against constant velocity, in numbers and in one paragraph."""
    change = 100.0 * (tuned["min_ade"] / scratch["min_ade"] - 1.0)
    better = "RMP + fine-tuning" if change < 0 else "scratch"
    ahead = {name: metrics["min_ade"] < constant["min_ade"] for name, metrics in (("finetuned (RMP)", tuned), ("scratch", scratch))}
    behind = [name for name, is_ahead in ahead.items() if not is_ahead]
    cv = (f"both are ahead of constant velocity ({constant['min_ade']:.3f})" if not behind
          else f"{' and '.join(behind)} {'is' if len(behind) == 1 else 'are'} behind constant velocity ({constant['min_ade']:.3f})")
    text = (f"Verdict of this run: RMP + fine-tuning minADE {tuned['min_ade']:.3f} against scratch {scratch['min_ade']:.3f} at the "
            f"same steps ({change:+.1f} %, {better} better); {cv}. One seed: the studies' seed spread is a few per cent. "
            + STUDIES_FOUND)
    return {"rmp_vs_scratch_min_ade_percent": change, "better": better, "ahead_of_constant_velocity": ahead, "text": text}


def _constant_velocity_row(config: dict[str, Any], data: Path) -> dict[str, float]:
    from rmp.baselines import evaluate_constant_velocity
    from rmp.data.loader import ScenarioDataset
    from rmp.metrics import build_metrics
    from rmp.training.modules import scored_agents

    dataset = ScenarioDataset(data / "test", config["data"]["max_agents"], config["data"]["max_polylines"])
    metrics = build_metrics(1, config["eval"]["convention"], False, float(config["eval"]["miss_threshold"]))
    agents = scored_agents(config)
    return evaluate_constant_velocity(dataset, metrics, agents)


DEMO_PRODUCTS = ("pretrain", "finetune", "scratch", "figures", "report.json", "comparison.txt")


def _clear_previous(out: Path) -> None:
    """A rerun of the demo replaces the report of an earlier one (its own run folders and files only)."""
    found = [out / name for name in DEMO_PRODUCTS if (out / name).exists()]
    if not found:
        return
    if not (out / "report.json").exists() and not any((path / "config.yaml").exists() for path in found if path.is_dir()):
        raise FileExistsError(f"{out}: holds files that are not a demo report; choose another --out")
    log.info("replacing the earlier demo report in %s", out)
    for path in found:
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def _figures(out: Path, data: Path, tuned: str, scratch: str) -> None:
    from rmp.plots.curves import plot_curves
    from rmp.plots.masks import plot_masks
    from rmp.plots.predictions import plot_predictions

    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    plot_masks(data / "test", 0, 0.75, figures / "masks_profiles.png")
    plot_masks(data / "test", 0, 0.75, figures / "masks_tasks.png", task=True)
    for index in (0, 1, 2):
        plot_predictions(Path(tuned), data, "test", index, figures / f"predictions_finetuned_{index}.png")
        plot_predictions(Path(scratch), data, "test", index, figures / f"predictions_scratch_{index}.png")
    plot_curves({"finetuned (RMP)": out / "finetune", "scratch": out / "scratch"}, "val/min_fde", figures / "val_min_fde.png")
    plot_curves({"pretrain": out / "pretrain"}, "val/hidden_min_ade", figures / "pretrain_hidden_minADE.png")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("reports/demo"),
                        help="report folder; an earlier demo report there is replaced (default %(default)s)")
    parser.add_argument("--data", type=Path, default=None, metavar="ROOT",
                        help="data root the simulated benchmark goes to (ROOT/train, ROOT/val, ROOT/test), reused when its "
                             "manifests match the preset, refused when they do not (default: "
                             + ", ".join(f"{folder} for --preset {name}" for name, folder in DATA_FOLDERS.items()) + ")")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default",
                        help="default: 6,000 / 600 / 1,000 windows of every SUMO network; tiny: 60 / 20 / 20 windows of one, "
                             "in well under a minute (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the simulated benchmark and of the three runs (default %(default)s)")
    parser.add_argument("--workers", type=int, default=2,
                        help="simulations run in parallel, and data loader workers (at most 2) for training (default %(default)s)")
    parser.add_argument("--train-windows", type=int, default=None,
                        help="training windows to simulate instead of the preset's (needs a new --data folder)")
    parser.add_argument("--pretrain-steps", type=int, default=None,
                        help="pretraining steps of 32 windows (default: the preset's, " +
                             " / ".join(f"{p[3]:,} {name}" for name, p in PRESETS.items()) + ")")
    parser.add_argument("--finetune-steps", type=int, default=None,
                        help="fine-tuning steps (default: the preset's, " + " / ".join(f"{p[4]:,} {name}" for name, p in PRESETS.items())
                             + "); the scratch baseline trains for pretrain + fine-tune steps (RMP's total budget)")
    parser.add_argument("--model", choices=DEMO_MODELS, default="autobot_ego",
                        help="AutoBot-Ego (focal agent) or AutoBot-Joint (every agent), CPU-scale preset")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides for all three runs")


def run(args: argparse.Namespace) -> int:
    run_demo(args.out, args.data, args.preset, args.seed, args.workers, args.train_windows, args.pretrain_steps,
             args.finetune_steps, list(args.overrides), args.model)
    return 0
