"""``--report``: a table rebuilt from result JSONs written here, on known numbers."""

import json
import math

import pytest

from rmp.cli import main
from rmp.experiments.report import mean_std
from rmp.experiments.spec import load_study, make_run

SPEC = """
study: toy
title: Toy study
budget: {pretrain: 100, finetune: 50, validate_every: 50}
seeds: [0, 1, 2]
runs:
  - {model: autobot_ego, init: [scratch, rmp]}
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade]
"""


def fake_result(init: str, seed: int, argoverse: float, nuscenes: float, fraction: float = 1.0) -> dict:
    fields = {"model": "autobot_ego", "init": init, "task": "motion", "seed": seed, "profile": "pointwise", "ratio": 0.75,
              "target_policy": "all", "init_decoder": True, "freeze_encoder": False, "fraction": fraction}
    run = make_run(fields)
    stages = {"pretrain": (100, 60.0), "finetune": (50, 30.0)} if init == "rmp" else {"scratch": (150, 80.0)}
    return {
        "study": "toy", "run": run.name, "group": run.group, "fields": run.fields(), "seed": seed, "quick": False,
        "data": {"root": "data/sumo", "train_windows": 20000},
        "evaluation": {"split": "test", "task": "motion", "scored": "model", "agents": "focal", "scenarios": 3000},
        "metrics": {"argoverse": {"min_ade": argoverse}, "nuscenes": {"min_ade": nuscenes}},
        "constant_velocity": {"agents": "focal", "argoverse": {"min_ade": 1.34}, "nuscenes": {"min_ade": 1.34}},
        "compute": {"unit": "steps", "total_samples": 150 * 32, "matched_to": None if init == "rmp" else "pretraining + fine-tuning",
                    "stages": {s: {"steps": n, "batch_size": 32, "seconds": t, "budget": n} for s, (n, t) in stages.items()}},
        "config": {"finetune" if init == "rmp" else "scratch": {"model": {"num_modes": 6}}},
        "curve": {"points": []},
    }


def test_mean_and_sample_std():
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    mean, std = mean_std([5.0])
    assert mean == 5.0 and math.isnan(std)


def test_report_rebuilds_the_table_from_json(tmp_path, capsys):
    spec = tmp_path / "toy.yaml"
    spec.write_text(SPEC)
    results = tmp_path / "results" / "toy"
    results.mkdir(parents=True)
    numbers = {"rmp": ([1.0, 2.0, 3.0], [0.9, 1.0, 1.1]), "scratch": ([2.0, 2.2, 2.4], [1.5, 1.6, 1.7])}
    for init, (argoverse, nuscenes) in numbers.items():
        for seed in (0, 1, 2):
            if init == "rmp" and seed == 2:
                continue  # one run missing: counted as 2/3 and listed
            result = fake_result(init, seed, argoverse[seed], nuscenes[seed])
            if init == "scratch" and seed == 1:  # resumed by a version that kept the last start's time only
                result["compute"]["stages"]["scratch"].update(seconds=5.0, resumed=True)
            if init == "scratch" and seed == 2:  # resumed, the time of every start counted
                result["compute"]["stages"]["scratch"].update(resumed=True, time_every_start=True)
            (results / f"{result['run']}.json").write_text(json.dumps(result))
    assert main(["experiment", str(spec), "--report", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "report" / "toy.md").read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| AutoBot-Ego")}
    scratch = next(v for k, v in rows.items() if "scratch" in k and "reference" not in v)
    assert "| 3/3 | 2.200 ± 0.200 | 1.600 ± 0.100 |" in scratch
    assert "150 steps × 32 = 4,800 scenarios (= RMP's total)" in scratch
    assert "| 1.3 min (1 resumed stage left out: the time of the last start only) |" in scratch  # 80 s, not (80+5+80)/3
    table = text.split("## Relative change")[0]
    rmp_row = next(line for line in table.splitlines() if line.startswith("| AutoBot-Ego, motion, RMP"))
    # mean of 1 and 2, sample std 0.707; nuScenes 0.95 +- 0.071
    assert "| 2/3 | 1.500 ± 0.707 | 0.950 ± 0.071 |" in rmp_row and "100 + 50 steps × 32" in rmp_row
    change = text.split("## Relative change")[1]
    # (1.5 - 2.2) / 2.2 = -31.8 %, ranges overlap; (0.95 - 1.6) / 1.6 = -40.6 %, they do not
    assert "-31.8 % (within noise)" in change and "-40.6 % (better)" in change
    assert "constant velocity (K = 1), focal agents" in text and "| 1.340 | 1.340 |" in text
    assert "autobot_ego-motion-rmp-seed2" in text.split("## Missing runs")[1]
    assert (tmp_path / "report" / "toy.png").stat().st_size > 5000
    # the budget paragraph names the baselines the study has, and only those
    assert "`scratch (equal total budget)` trains for RMP's pretraining + fine-tuning budget" in text
    assert "equal wall-clock" not in text and "own plateau" not in text


def test_the_budget_paragraph_of_a_scratch_only_study_matches_nothing():
    from rmp.experiments.report import _matching_text

    assert _matching_text({"scratch_plateau"}).startswith("No RMP run: every row trains from scratch, so no compute is matched; "
                                                          "each trains to its own plateau.")
    both = _matching_text({"rmp", "scratch_time", "scratch_plateau"})
    assert "equal wall-clock" in both and "own plateau" in both and "equal total budget" not in both


def test_the_budget_line_names_only_the_stages_a_study_plans():
    from rmp.experiments.spec import Budget, Plateau

    plateau = Budget("steps", None, None, 100, Plateau(patience=10, max_steps=6000, min_delta=0.0))
    scratch_only = plateau.describe({"scratch_plateau"})
    assert scratch_only == ("every stage (scratch_plateau) until validation has not improved for 10 validations (at most 6000 "
                            "steps); validating every 100 steps")
    full = plateau.describe({"rmp", "scratch", "scratch_plateau"})
    assert full.startswith("every stage (pretraining, fine-tuning, scratch_plateau)") and "scratch: the steps x batch" in full
    assert "scratch_ft" not in full and "wall-clock" not in full
    steps = Budget("steps", 400, 400, 50)
    assert steps.describe({"rmp", "scratch"}) == "RMP: 400 steps pretraining + 400 steps fine-tuning; scratch: 800 steps (the same total)"
    assert steps.describe({"scratch"}) == "scratch: 800 steps"
    assert "at most 4 x 800 steps" in steps.describe({"scratch_plateau"}) and "RMP" not in steps.describe({"scratch_plateau"})
    assert all(name in steps.describe() for name in ("RMP", "scratch:", "scratch_ft", "scratch_time", "scratch_plateau"))


def test_report_refuses_quick_results_and_an_empty_folder(tmp_path):
    spec = tmp_path / "toy.yaml"
    spec.write_text(SPEC)
    study = load_study(spec)
    from rmp.experiments.report import write_report

    with pytest.raises(ValueError, match="no result JSONs"):
        write_report(study, tmp_path / "none", tmp_path / "report")
    folder = tmp_path / "results"
    folder.mkdir()
    result = fake_result("scratch", 0, 1.0, 1.0) | {"quick": True}
    (folder / "a.json").write_text(json.dumps(result))
    with pytest.raises(ValueError, match="quick"):
        write_report(study, folder, tmp_path / "report")


GOALS = """
  goals:
    - {label: "RMP cuts it by 30 %", row: {init: rmp}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -30}
    - {label: "RMP cuts it by half", row: {init: rmp}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -50}
    - {label: "scratch on 5 % of the data is at least 50 % worse", row: {init: scratch, fraction: 0.05},
       reference: {fraction: 1.0}, metric: nuscenes/min_ade, at_least: 50}
    - {label: "on a subset", row: {init: rmp}, reference: {init: scratch}, subset: followers, metric: nuscenes/min_ade,
       at_most: -10}
"""


def goal_rows(study, results):
    from rmp.experiments.report import goal_lines

    planned = {}
    for run in study.runs:
        planned[run.group] = planned.get(run.group, 0) + 1
    return [goal_lines(goal, results, study, planned) for goal in study.report.goals]


def test_goals_are_read_off_the_results_open_until_every_seed_is_in(tmp_path):
    spec = tmp_path / "toy.yaml"
    spec.write_text(SPEC + GOALS)
    study = load_study(spec)
    nuscenes = {"rmp": [0.9, 1.0, 1.1], "scratch": [1.5, 1.6, 1.7]}
    results = []
    for init, values in nuscenes.items():
        for seed, value in enumerate(values):
            result = fake_result(init, seed, 1.0, value)
            # the followers: a further 1 % in RMP's favour over the headline
            result["subsets"] = {"followers": {"nuscenes": {"min_ade": value * (0.99 if init == "rmp" else 1.0) * 2}}}
            results.append(result)
    results += [fake_result("scratch", seed, 1.0, value, fraction=0.05) for seed, value in enumerate([2.5, 2.6, 2.7])]
    partial = [r for r in results if not (r["fields"]["init"] == "rmp" and r["seed"] == 2)]
    cut30, half, worse, subset = (lines[0] for lines in goal_rows(study, partial))
    # (0.95 - 1.6) / 1.6 = -40.6 %, ranges apart, but one RMP seed is missing
    assert cut30["change"] == pytest.approx(-40.625) and cut30["verdict"] == "open (2 of 3 seeds; so far met)"
    assert cut30["seeds"] == {0: pytest.approx(-40.0), 1: pytest.approx(-37.5)}
    cut30, half, worse, subset = (lines[0] for lines in goal_rows(study, results))
    assert cut30["change"] == pytest.approx(-37.5) and cut30["verdict"] == "**met**"
    assert half["verdict"] == "**not met**"  # -37.5 % is not a cut by half
    assert worse["change"] == pytest.approx(62.5) and worse["verdict"] == "**met**"  # 2.6 against 1.6
    assert subset["change"] == pytest.approx(-38.1, abs=0.1) and subset["spread"] == "better"
    assert subset["verdict"] == "**met**"  # the followers are read, not the headline: RMP is 0.99 x 0.625 of scratch there
    # the report carries the section; the ranges overlapping fails a goal whatever the mean says
    overlap = [fake_result(i, s, 1.0, v) for i, vs in {"rmp": [0.5, 1.0, 1.5], "scratch": [1.5, 1.6, 1.7]}.items()
               for s, v in enumerate(vs)]
    cut30 = goal_rows(study, overlap)[0][0]
    assert cut30["change"] == pytest.approx(-37.5) and cut30["spread"] == "within noise" and cut30["verdict"] == "**not met**"
    from rmp.experiments.report import render_markdown

    text = render_markdown(study, results, None)
    section = text.split("## Goals")[1].split("## Results")[0]
    assert "| RMP cuts it by 30 % (-30 % or less, ranges apart) |" in section and "| -37.5 % (better) | -40.0 / -37.5 / -35.3 | **met** |" in section
    assert "scratch on 5 % of the data is at least 50 % worse (+50 % or more, ranges apart)" in section


@pytest.mark.parametrize("goal, message", [
    ("{label: x, row: {init: rmp}, reference: {init: scratch}, metric: nuscenes/min_ade}", "needs one bound"),
    ("{label: x, row: {init: rmp}, reference: {init: scratch}, metric: min_ade, at_most: -5}", "CONVENTION/NAME"),
    ("{label: x, row: {}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -5}", "row must be a non-empty"),
    ("{label: x, row: {init: rmp}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -5, by: 3}", "unknown keys"),
    ("{label: x, row: {init: scratch}, reference: {init: rmp}, metric: nuscenes/min_ade, at_least: 5}", "the other way round"),
])
def test_a_malformed_goal_is_refused_naming_the_file(tmp_path, goal, message):
    spec = tmp_path / "toy.yaml"
    spec.write_text(SPEC + f"  goals:\n    - {goal}\n")
    with pytest.raises(ValueError, match=message) as error:
        load_study(spec)
    assert "toy.yaml: report.goals[0]" in str(error.value)


def test_list_prints_each_goal_verdict(tmp_path, capsys):
    spec = tmp_path / "toy.yaml"
    spec.write_text(SPEC + GOALS)
    folder = tmp_path / "results" / "toy"
    folder.mkdir(parents=True)
    for init, values in {"rmp": [0.9, 1.0, 1.1], "scratch": [1.5, 1.6, 1.7]}.items():
        for seed, value in enumerate(values):
            result = fake_result(init, seed, 1.0, value)
            (folder / f"{result['run']}.json").write_text(json.dumps(result))
    assert main(["experiment", str(spec), "--list", "--out", str(tmp_path)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("goal")]
    assert lines[0] == ("goal  RMP cuts it by 30 % (-30 % or less, ranges apart) -- autobot_ego-motion-rmp: -37.5 % "
                        "(per seed -40.0 / -37.5 / -35.3) -> met")
    assert lines[1].endswith("-> not met")
    assert lines[2].endswith("open, no result yet") and lines[3].endswith("open, no result yet")  # no 5 % run, no subsets
