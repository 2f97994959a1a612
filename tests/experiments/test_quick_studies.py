"""The quick mode of every study other than motion (``test_runner`` covers motion) end to end on the
synthetic root, one seed each: conditional and occlusion (AutoBot-Joint; occlusion on ray-traced
labels), data efficiency and the ablations (AutoBot-Ego), each with its report."""

import json

import pytest

from rmp.cli import main

from .checks import assert_quick_result


def _quick(study: str, data, out, *only: str) -> dict[str, dict]:
    assert main(["experiment", study, "--quick", "--data", str(data), "--out", str(out), "--only", *only]) == 0
    results = {path.stem: json.loads(path.read_text()) for path in (out / "results" / study).glob("*.json")}
    assert (out / "report" / f"{study}.md").exists() and (out / "report" / f"{study}.png").exists()
    for result in results.values():
        assert_quick_result(result)
    return results


def test_conditional_study_scores_both_tasks_on_the_same_agents(synthetic_root, tmp_path):
    results = _quick("conditional", synthetic_root, tmp_path, "*-seed0")
    assert sorted(results) == sorted(f"autobot_joint-{task}-{init}-seed0" for task in ("conditional", "motion")
                                     for init in ("rmp-decoder_fresh", "scratch"))
    counts = {name: r["metrics"]["argoverse"]["num_agents"] for name, r in results.items()}
    assert len(set(counts.values())) == 1, counts  # conditional and motion runs: the same scored set
    for result in results.values():
        assert result["evaluation"]["scored"] == "conditional"
    # the models differ in what they see, so their figures differ
    a, b = (results[f"autobot_joint-{task}-scratch-seed0"]["metrics"]["argoverse"]["min_ade"] for task in ("conditional", "motion"))
    assert a != b


def test_occlusion_study_evaluates_every_run_under_the_occlusion_mask(synthetic_root, tmp_path):
    from rmp.data.cache import ScenarioCache

    # quick mode ray-traces the labels into a copy of the data, never into the data given
    results = _quick("occlusion", synthetic_root, tmp_path, "*-seed0")
    assert not ScenarioCache(synthetic_root / "test").has("visibility")
    assert ScenarioCache(tmp_path / "runs" / "data-labelled" / "test").has("visibility")
    assert sorted(results) == sorted(f"autobot_joint-{task}-{init}-seed0" for task in ("motion", "occlusion")
                                     for init in ("rmp-decoder_fresh", "scratch"))
    for result in results.values():
        # the model that never saw an occlusion mask is evaluated under one too, on the occluded agents
        assert result["evaluation"]["task"] == "occlusion" and result["evaluation"]["scored"] == "occluded"
    counts = {r["metrics"]["argoverse"]["num_agents"] for r in results.values()}
    assert len(counts) == 1


def test_full_occlusion_study_without_labels_says_how_to_make_them(synthetic_root, tmp_path):
    from rmp.experiments.runner import Layout, prepare_data
    from rmp.experiments.spec import load_study

    study = load_study("occlusion")
    with pytest.raises(ValueError, match=r"needs occlusion labels in .*: run rmp label-occlusion .*train"):
        prepare_data(study, study.runs, synthetic_root, Layout.for_study(study, tmp_path))


@pytest.mark.parametrize(("study", "only", "expected"), [
    ("data_efficiency", ["*-data25-seed0"], ["autobot_ego-motion-rmp-decoder_fresh-data25-seed0",
                                             "autobot_ego-motion-scratch-data25-seed0"]),
    ("ablations", ["autobot_ego-motion-scratch-seed0", "*-time50-*seed0"], ["autobot_ego-motion-rmp-time50-decoder_fresh-seed0",
                                                                             "autobot_ego-motion-scratch-seed0"]),
])
def test_ego_studies_run_end_to_end(synthetic_root, tmp_path, study, only, expected):
    results = _quick(study, synthetic_root, tmp_path, *only)
    assert sorted(results) == expected
    rmp = next(r for name, r in results.items() if "-rmp-" in name)
    scratch = next(r for name, r in results.items() if "-scratch-" in name)
    assert scratch["compute"]["total_samples"] == rmp["compute"]["total_samples"]  # equal total budget


def test_joint_motion_rows_are_also_read_on_the_focal_agent(synthetic_root, tmp_path):
    """AutoBot-Joint is scored on every scored agent; its result also holds its figures on the focal
    agent, the set of AutoBot-Ego and HiVT, with constant velocity on that set, and the report compares
    every row there."""
    results = _quick("motion", synthetic_root, tmp_path, "autobot_joint-motion-scratch-seed0", "autobot_ego-motion-scratch-seed0")
    joint, ego = results["autobot_joint-motion-scratch-seed0"], results["autobot_ego-motion-scratch-seed0"]
    assert "focal_agent" not in ego and joint["evaluation"]["agents"] == "scored"
    for convention in ("argoverse", "nuscenes"):
        focal = joint["focal_agent"]["metrics"][convention]
        # one agent a scene: the focal one; the same set and baseline as the per-agent model
        assert focal["num_agents"] == focal["num_scenarios"] == ego["metrics"][convention]["num_agents"]
        baseline = joint["focal_agent"]["constant_velocity"][convention]
        assert {k: baseline[k] for k in ego["constant_velocity"][convention]} == pytest.approx(ego["constant_velocity"][convention])
        assert focal["num_agents"] < joint["metrics"][convention]["num_agents"]
        # for a single agent the joint metrics are the per-agent ones
        assert focal["joint_min_fde"] == pytest.approx(focal["min_fde"])
    report = (tmp_path / "report" / "motion.md").read_text()
    section = report.split("## Every model on the focal agent")[1].split("##")[0]
    assert "AutoBot-Joint" in section and "AutoBot-Ego" in section and "constant velocity (K = 1), focal agents" in section
    assert f"{joint['focal_agent']['metrics']['argoverse']['min_fde']:.3f}" in section


def test_hard_occlusion_study_scores_every_subset_over_several_observers(synthetic_root, tmp_path):
    from rmp.data.cache import ScenarioCache
    from rmp.evaluation.occlusion import REFERENCES, SUBSETS
    from rmp.experiments.runner import VIEWS

    results = _quick("occlusion_hard", synthetic_root, tmp_path, "autobot_joint-motion-*-unanchored-seed0", "autobot_joint-motion-scratch-seed0")
    assert sorted(results) == ["autobot_joint-motion-rmp-unanchored-seed0", "autobot_joint-motion-scratch-seed0",
                               "autobot_joint-motion-scratch-unanchored-seed0"]
    # the test split of the labelled copy holds every observer's labels; training splits one view
    assert ScenarioCache(tmp_path / "runs" / "data-labelled" / "test").observers == VIEWS
    for name, result in results.items():
        assert result["fields"]["anchor"] is ("unanchored" not in name)
        assert result["evaluation"]["scored"] == "occluded_subsets" and result["evaluation"]["views"] == VIEWS
        assert set(result["subsets"]) == set(SUBSETS) and set(result["subsets_constant_velocity"]) == set(REFERENCES)
        occluded = result["subsets"]["occluded"]["argoverse"]
        assert occluded == result["metrics"]["argoverse"] and occluded["num_agents"] > 0
        for subset in SUBSETS:  # every subset is part of the occluded agents
            assert result["subsets"][subset]["nuscenes"]["num_agents"] <= occluded["num_agents"]
        full = result["subsets_full_history"]  # the same checkpoint given every history cell, on the same agents
        assert {n: full[n]["argoverse"]["num_agents"] for n in SUBSETS} == {n: result["subsets"][n]["argoverse"]["num_agents"] for n in SUBSETS}
        fair = result["constant_velocity"]["argoverse"]
        assert fair["num_agents"] == occluded["num_agents"] and result["constant_velocity_stored"]["argoverse"]["min_ade"] != fair["min_ade"]
    # the same agents for every run (the subsets depend on the data and the mask, not on the weights)
    assert len({r["subsets"]["hidden_5"]["argoverse"]["num_agents"] for r in results.values()}) == 1
    report = (tmp_path / "report" / "occlusion_hard.md").read_text()
    assert "Subset `hidden_5`" in report and "from their shown cells" in report and "unanchored head" in report
    assert "given the full history, subset `hidden_5`" in report


def test_interacting_ego_study_scores_both_tasks_on_the_same_subsets(synthetic_root, tmp_path):
    from rmp.evaluation.conditional import SUBSETS

    results = _quick("conditional_ego", synthetic_root, tmp_path, "*-scratch-seed0")
    assert sorted(results) == ["autobot_joint-conditional-scratch-seed0", "autobot_joint-motion-scratch-seed0"]
    for result in results.values():
        assert result["evaluation"]["scored"] == "conditional_subsets"
        assert result["config"]["scratch"]["model"]["plan_queries"] is True
        assert set(result["subsets"]) == set(SUBSETS) and result["metrics"] == result["subsets"]["all"]
        assert result["paper"]["rmp_paper"]["num_agents"] > result["metrics"]["argoverse"]["num_agents"]
    tasks = {r["evaluation"]["task"] for r in results.values()}
    assert tasks == {"conditional", "motion"}
    # the conditional run also given the ego at constant velocity: the same agents, other predictions
    conditional, motion = results["autobot_joint-conditional-scratch-seed0"], results["autobot_joint-motion-scratch-seed0"]
    assert "subsets_counterfactual_plan" not in motion
    counterfactual = conditional["subsets_counterfactual_plan"]
    for subset in SUBSETS:
        assert counterfactual[subset]["nuscenes"]["num_agents"] == conditional["subsets"][subset]["nuscenes"]["num_agents"]
    assert counterfactual["all"]["nuscenes"]["min_ade"] != conditional["subsets"]["all"]["nuscenes"]["min_ade"]
    # the same agents for both tasks in every subset: they are a function of the data only
    for subset in SUBSETS:
        assert len({r["subsets"][subset]["nuscenes"]["num_agents"] for r in results.values()}) == 1
    report = (tmp_path / "report" / "conditional_ego.md").read_text()
    assert "Subset `influenced`" in report and "The RMP paper's convention" in report
    assert "given the ego at constant velocity instead of its plan, subset `followers`" in report
