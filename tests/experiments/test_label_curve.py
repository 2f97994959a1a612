"""``label_curve``: scratch to its plateau on 200-20,000 windows of two benchmark versions; the
``benchmark`` axis puts the version into the data root, the run names and the report, and every point
is read against the 20,000-window point of its own benchmark."""

from __future__ import annotations

from pathlib import Path

from rmp.experiments import runner
from rmp.experiments.report import build_rows, line_series, render_markdown
from rmp.experiments.spec import load_study, make_run

WINDOWS = (50, 200, 1000, 5000, 20000)


def test_label_curve_expands_both_benchmarks_at_every_window_count():
    study = load_study("label_curve")
    assert len(study.runs) == (2 * len(WINDOWS) + 2) * 3
    assert {run.init for run in study.runs} == {"scratch_plateau"} and study.budget.plateau is not None
    by_name = {run.name: run for run in study.runs}
    for benchmark in ("sumo", "sumo_v2"):
        for windows in WINDOWS:
            run = by_name[f"autobot_ego-motion-scratch_plateau-w{windows}-bench_{benchmark}-seed0"]
            assert run.benchmark == benchmark and run.windows == windows
            assert study.data_root(run) == Path(f"data/{benchmark}")
    assert runner.data_command(Path("data/sumo_v2")) == "rmp data sumo data/sumo_v2 --benchmark v2"
    # v2's drivers at v1's horizon, the ends of the curve: which change matters
    assert {run.windows for run in study.runs if run.benchmark == "sumo_v2_3s"} == {200, 20000}
    assert runner.data_command(Path("data/sumo_v2_3s")) == "rmp data sumo data/sumo_v2_3s --benchmark v2 --future-seconds 3"
    # a pretraining of a benchmark reads that benchmark's data: its key names it
    rmp = make_run({"model": "autobot_ego", "init": "rmp", "task": "motion", "seed": 1, "profile": "pointwise", "ratio": 0.75,
                    "target_policy": "all", "init_decoder": False, "freeze_encoder": False, "benchmark": "sumo_v2"})
    assert rmp.pretrain_key == "autobot_ego-pointwise-r75-all-bench_sumo_v2-seed1"


def _result(benchmark: str, windows: int, seed: int, value: float) -> dict:
    run = make_run({"model": "autobot_ego", "init": "scratch_plateau", "task": "motion", "seed": seed, "windows": windows,
                    "benchmark": benchmark})
    return {"study": "label_curve", "run": run.name, "group": run.group, "fields": run.fields(), "seed": seed, "quick": False,
            "data": {"root": f"data/{benchmark}", "train_windows": 20000, "task_train_windows": windows},
            "evaluation": {"split": "test", "task": "motion", "scored": "model", "agents": "focal", "scenarios": 3000},
            "metrics": {"nuscenes": {"min_ade": value}, "argoverse": {"min_ade": value}},
            "constant_velocity": {"agents": "focal", "nuscenes": {"min_ade": 2.0}},
            "compute": {"unit": "steps", "total_samples": 640, "matched_to": None,
                        "stages": {"scratch": {"steps": 20, "batch_size": 32, "seconds": 1.0, "budget": 2000}}},
            "config": {"scratch": {"model": {"num_modes": 6}}}, "curve": {"points": []}}


def test_each_point_is_read_against_the_largest_set_of_its_own_benchmark():
    study = load_study("label_curve")
    # v1 flat (0.80 at 200 windows against 0.78), v2 label-limited (1.50 against 1.00)
    values = {("sumo", 200): 0.80, ("sumo", 20000): 0.78, ("sumo_v2", 200): 1.50, ("sumo_v2", 20000): 1.00}
    results = [_result(benchmark, windows, seed, value + 0.01 * seed) for (benchmark, windows), value in values.items()
               for seed in (0, 1)]
    series = line_series(build_rows(results, study), "windows")
    assert set(series) == {"AutoBot-Ego, motion, scratch (own plateau), benchmark sumo",
                           "AutoBot-Ego, motion, scratch (own plateau), benchmark sumo_v2"}
    text = render_markdown(study, results, "label_curve.png")
    table = text.split("## Relative change vs 20,000 windows (same benchmark)")[1].split("\n## ")[0]
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if "200 training windows" in line}
    v1 = next(line for label, line in rows.items() if "benchmark sumo)" in label)
    v2 = next(line for label, line in rows.items() if "benchmark sumo_v2)" in label)
    assert "+2.5 % (worse)" in v1 and "benchmark sumo)" in v1.split("|")[2]  # 0.805 against 0.785, its own benchmark's
    assert "+49.8 %" in v2 and "benchmark sumo_v2)" in v2.split("|")[2]  # 1.505 against 1.005
    # constant velocity differs between the benchmarks: a row for each, named by its data root
    for result in results:
        if result["fields"]["benchmark"] == "sumo_v2":
            result["constant_velocity"] = {"agents": "focal", "nuscenes": {"min_ade": 3.0}}
    text = render_markdown(study, results, "label_curve.png")
    cv = [line for line in text.split("## Results")[1].split("\n## ")[0].splitlines() if line.startswith("| constant velocity")]
    assert len(cv) == 2 and "`data/sumo`" in cv[0] and "2.000" in cv[0] and "`data/sumo_v2`" in cv[1] and "3.000" in cv[1]


def test_quick_label_curve_records_the_benchmark_of_each_point(synthetic_root, tmp_path):
    from .test_regimes import _quick

    names = ["autobot_ego-motion-scratch_plateau-w16-bench_sumo-seed0", "autobot_ego-motion-scratch_plateau-w48-bench_sumo_v2-seed0"]
    results = _quick("label_curve", synthetic_root, tmp_path, *names)
    assert sorted(results) == sorted(names)
    small, large = results[names[0]], results[names[1]]
    assert small["fields"]["benchmark"] == "sumo" and large["fields"]["benchmark"] == "sumo_v2"
    assert (small["data"]["task_train_windows"], large["data"]["task_train_windows"]) == (16, 48)
    assert "benchmark sumo_v2" in (tmp_path / "report" / "label_curve.md").read_text()
