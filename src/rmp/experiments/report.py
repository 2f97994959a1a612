"""``rmp experiment NAME --report``: the result JSONs of a study as a Markdown table and a figure.

Runs that differ only in their seed form one row: mean +- sample standard deviation (n - 1) over
seeds, the number of runs, the compute of the row (steps x batch and wall-clock, per stage). A
second table gives each row's relative change in % against its reference (by default the scratch
baseline of the same model, task and data), with a verdict: ``better`` / ``worse`` when the two
mean +- std ranges do not overlap, else ``within noise``. Every metric here is an error (lower is
better), so a negative change is an improvement.
"""

from __future__ import annotations

import json
import math
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

from rmp.experiments.spec import INIT_LABELS, MODEL_LABELS, Goal, Study, group_label, group_name, reference_fields

METRIC_LABELS = {
    "min_ade": "minADE_{k}", "min_fde": "minFDE_{k}", "mr": "MR_{k}", "brier_min_fde": "brier-minFDE_{k}",
    "joint_min_ade": "joint minADE_{k}", "joint_min_fde": "joint minFDE_{k}", "joint_mr": "joint MR_{k}",
    "joint_brier_min_fde": "joint brier-minFDE_{k}",
}
CONVENTION_LABELS = {"argoverse": "AV", "nuscenes": "nuSc", "nuscenes_keyframes": "nuSc keyframes"}
INIT_COLOURS = {"rmp": "tab:blue", "scratch": "tab:orange", "scratch_time": "tab:red", "scratch_ft": "tab:gray",
                "scratch_plateau": "tab:green"}


def load_results(folder: Path, study: str | None = None) -> list[dict[str, Any]]:
    """Every ``*.json`` result in ``folder`` (of ``study`` if given), sorted by run name."""
    results = []
    for path in sorted(Path(folder).glob("*.json")):
        payload = json.loads(path.read_text())
        if study is None or payload.get("study") == study:
            results.append(payload)
    return results


def metric_value(result: dict[str, Any], key: str) -> float | None:
    """``CONVENTION/NAME`` of a result's headline metrics (None when that model has no such metric)."""
    convention, _, name = key.partition("/")
    value = result["metrics"].get(convention, {}).get(name)
    return None if value is None else float(value)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1; NaN for a single value)."""
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else math.nan


def metric_label(key: str, k: int) -> str:
    convention, _, name = key.partition("/")
    label = METRIC_LABELS.get(name, name).format(k=k)
    if name in ("min_ade", "joint_min_ade"):
        label += f" ({CONVENTION_LABELS.get(convention, convention)})"
    elif convention != "argoverse":
        label += f" ({convention})"
    return label


def _format(mean: float, std: float, digits: int = 3) -> str:
    if math.isnan(mean):
        return "–"
    return f"{mean:.{digits}f}" if math.isnan(std) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _group_key(fields: dict[str, Any]) -> str:
    return group_name(fields)


def whole_time(stage: dict) -> bool:
    """Whether a stage's recorded seconds cover its whole training: not resumed, or resumed by a
    version that counts every start (``time_every_start``; earlier ones kept the last start only)."""
    return not stage.get("resumed", False) or bool(stage.get("time_every_start", False))


class Row:
    """The runs of one group (every seed) and their statistics."""

    def __init__(self, results: list[dict[str, Any]]):
        self.results = results
        self.fields = dict(results[0]["fields"])
        self.name = _group_key(self.fields)
        self.label = group_label(self.fields)

    def stats(self, key: str) -> tuple[float, float, int]:
        values = [v for v in (metric_value(r, key) for r in self.results) if v is not None and math.isfinite(v)]
        if not values:
            return math.nan, math.nan, 0
        mean, std = mean_std(values)
        return mean, std, len(values)

    def compute_text(self) -> tuple[str, str]:
        """(steps x batch, wall-clock) of this row, the stages joined by ``+``."""
        first = self.results[0]["compute"]
        stages = list(first["stages"])
        steps = " + ".join(str(first["stages"][s]["steps"]) for s in stages)
        batch = first["stages"][stages[0]]["batch_size"]
        samples = first["total_samples"]
        rule = first.get("matched_to") or ""
        matched = {"pretraining + fine-tuning": " (= RMP's total)", "fine-tuning only": " (= RMP's fine-tuning)"}.get(rule, "")
        if rule.startswith("wall-clock"):
            matched = " (= RMP's wall-clock)"
        minutes, partial = [], 0
        for s in stages:
            timed = [r["compute"]["stages"][s]["seconds"] for r in self.results if whole_time(r["compute"]["stages"][s])]
            partial += len(self.results) - len(timed)
            minutes.append(np.mean(timed) / 60 if timed else math.nan)
        wall = " + ".join("?" if math.isnan(m) else f"{m:.1f}" for m in minutes) + " min"
        if partial:
            wall += f" ({partial} resumed stage{'s' if partial > 1 else ''} left out: the time of the last start only)"
        unit = first["unit"]
        if any(first["stages"][s].get("cap") for s in stages):  # trained to a plateau: the steps differ by seed
            steps = " + ".join(f"{np.mean([r['compute']['stages'][s]['steps'] for r in self.results]):.0f}" for s in stages)
            last = [r["compute"]["stages"][stages[-1]] for r in self.results]
            stops = [stage.get("stopped") for stage in last]
            text = f"{steps} steps × {batch} (mean; to a plateau: {stops.count('plateau')}/{len(stops)} stopped on it"
            best = [(stage["best_value"], stage["best_step"]) for stage in last if stage.get("best_value") is not None]
            if best:  # what a recipe is chosen on: the last stage's best validation (never the test split)
                text += (f"; best validation {np.mean([v for v, _ in best]):.3f} at step "
                         f"{np.mean([s for _, s in best]):.0f}")
            return text + ")", wall
        if unit == "steps":
            return f"{steps} steps × {batch} = {samples:,} scenarios{matched}", wall
        budget = " + ".join(f"{np.mean([r['compute']['stages'][s]['budget'] for r in self.results]):.1f}" for s in stages)
        steps = " + ".join(f"{np.mean([r['compute']['stages'][s]['steps'] for r in self.results]):.0f}" for s in stages)
        return f"{budget} min{matched}; {steps} steps × {batch} (mean)", wall


def build_rows(results: list[dict[str, Any]], study: Study | None = None) -> list[Row]:
    """Results grouped by run group, in the study's order (then any other group, sorted)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        groups.setdefault(_group_key(result["fields"]), []).append(result)
    order = list(dict.fromkeys(r.group for r in study.runs)) if study else []
    names = [n for n in order if n in groups] + sorted(n for n in groups if n not in order)
    return [Row(sorted(groups[name], key=lambda r: r["seed"])) for name in names]


def relative_change(row: Row, reference: Row, key: str) -> tuple[float, str]:
    """(change of the mean in % of the reference's mean, verdict)."""
    mean, std, _ = row.stats(key)
    ref_mean, ref_std, _ = reference.stats(key)
    if math.isnan(mean) or math.isnan(ref_mean) or ref_mean == 0:
        return math.nan, ""
    change = 100.0 * (mean - ref_mean) / abs(ref_mean)
    spread = (0.0 if math.isnan(std) else std) + (0.0 if math.isnan(ref_std) else ref_std)
    if math.isnan(std) or math.isnan(ref_std):
        verdict = "one seed"
    elif abs(mean - ref_mean) > spread:
        verdict = "better" if mean < ref_mean else "worse"
    else:
        verdict = "within noise"
    return change, verdict


CV_LABELS = {
    "conditional": "constant velocity (K = 1), the same agents",
    "occluded": "constant velocity (K = 1), the same agents, from their last visible history cell (its stored velocity)",
    "shown_cells": "constant velocity (K = 1), the same agents, from their shown cells (the model's information)",
    "paper_conditional": "constant velocity (K = 1) from the shown cells, the ego's given future counted as exact (as the "
                         "conditional rows)",
    "paper_motion": "constant velocity (K = 1) from the shown cells, the ego predicted too (as the motion rows)",
    "stored_velocity": "constant velocity (K = 1), the same agents, the stored velocity of the last shown cell "
                       "(privileged: not a model input)",
}


def _cv_rows(results: list[dict[str, Any]], metrics: list[str]) -> list[tuple[str, dict[str, float]]]:
    """One constant-velocity row per agent set (and per data root, where the results read several: e.g.
    two versions of a benchmark)."""
    rows: dict[str, tuple[str, dict[str, float]]] = {}
    roots = {r.get("data", {}).get("root") for r in results}
    for result, key in [(r, k) for r in results for k in ("constant_velocity", "constant_velocity_stored")]:
        cv = result.get(key) or {}
        if not cv:
            continue
        values = {}
        for key in metrics:
            convention, _, name = key.partition("/")
            value = cv.get(convention, {}).get(name)
            if value is not None:
                values[key] = float(value)
        agents = cv.get("agents", "?")
        label = CV_LABELS.get(agents, f"constant velocity (K = 1), {agents} agents")
        if len(roots) > 1:
            label += f", `{result['data']['root']}`"
        signature = label + json.dumps(values, sort_keys=True)
        rows.setdefault(signature, (label, values))
    return list(rows.values())


def render_markdown(study: Study, results: list[dict[str, Any]], figure_name: str | None) -> str:
    rows = build_rows(results, study)
    metrics = list(study.report.metrics)
    first = results[0]
    stage = "finetune" if "finetune" in first["config"] else next(iter(first["config"]))
    k = int(first["config"][stage]["model"]["num_modes"])
    planned = planned_seeds(study)
    evaluation = first["evaluation"]
    lines = [f"# {study.title}", ""]
    if study.quick or any(r.get("quick") for r in results):
        lines += ["> **Quick mode**: tiny data, networks and budgets. These numbers only show that the pipeline runs.", ""]
    if study.description:
        lines += [study.description, ""]
    lines += [
        f"*Generated by `rmp experiment {study.name} --report` from {len(results)} result files "
        f"(`results/{study.name}/*.json`) on {time.strftime('%Y-%m-%d')}; edit the study (`configs/experiments/{study.name}.yaml`), "
        "not this page.*",
        "",
        f"- **Data**: {_data_text(results)}, evaluated on the "
        f"`{evaluation['split']}` split ({evaluation['scenarios']:,} scenarios) under the `{evaluation['task']}` mask; "
        f"scored agents: {_scored_text(evaluation)}.",
        f"- **Budget**: {study.budget.describe({run.init for run in study.runs})}; seeds {', '.join(map(str, study.seeds))}. "
        f"{_matching_text({run.init for run in study.runs})}Wall-clock is each stage's mean over seeds on the machine that ran it.",
        _evaluated_state(results),
        f"- **Metrics**: K = {k}; minADE (AV) is the ADE of the mode with the best endpoint (Argoverse), minADE (nuSc) the minimum "
        "ADE over modes (nuScenes, the convention of the RMP paper); minFDE, MR (endpoint error > 2 m) and brier-minFDE in the "
        "Argoverse convention. All in metres except MR; lower is better. ± is the sample standard deviation over seeds (n − 1).",
        "",
    ]
    lines += _goal_section(study, results, k, planned)
    lines += _tables(study, rows, results, metrics, k, planned)
    lines += _focal_section(rows, results, metrics, k)
    lines += _subset_sections(study, results, metrics, k, planned)
    if figure_name:
        lines += ["## Figure", "", f"![{study.title}]({figure_name})", "", _figure_caption(study), ""]
    missing = [run.name for run in study.runs if run.name not in {r["run"] for r in results}]
    if missing:
        lines += ["## Missing runs", "", f"{len(missing)} of {len(study.runs)} planned runs have no result yet "
                  f"(`rmp experiment {study.name}` runs them): " + ", ".join(f"`{m}`" for m in missing[:40])
                  + (" ..." if len(missing) > 40 else ""), ""]
    if study.notes:
        lines += ["## Notes", "", study.notes, ""]
    return "\n".join(lines)


def goal_lines(goal: Goal, results: list[dict[str, Any]], study: Study | None, planned: dict[str, int]) -> list[dict[str, Any]]:
    """Each row a goal names against its reference: the change of the mean, the change of each seed
    present in both, and the verdict (``met`` / ``not met``, ``open`` while seeds are missing)."""
    if goal.subset is not None:
        results = [subset_view(r, goal.subset) for r in results if goal.subset in (r.get("subsets") or {})]
    rows = build_rows(results, study)
    by_name = {row.name: row for row in rows}
    wanted = dict(goal.row)
    lines = []
    for row in rows:
        if any(row.fields.get(key) != value for key, value in wanted.items()):
            continue
        target = _group_key(reference_fields(row.fields, dict(goal.reference)))
        reference = by_name.get(target)
        line: dict[str, Any] = {"row": row, "reference": reference, "change": math.nan, "seeds": {}, "verdict": "open: no reference result"}
        if reference is None or target == row.name:
            lines.append(line)
            continue
        change, spread = relative_change(row, reference, goal.metric)
        theirs = {r["seed"]: metric_value(r, goal.metric) for r in reference.results}
        for result in row.results:
            mine, ref = metric_value(result, goal.metric), theirs.get(result["seed"])
            if mine is not None and ref:
                line["seeds"][result["seed"]] = 100.0 * (mine - ref) / abs(ref)
        reached = goal.reached(change, spread)
        seeds = min(row.stats(goal.metric)[2], reference.stats(goal.metric)[2])
        needed = max(planned.get(row.name, len(row.results)), planned.get(reference.name, len(reference.results)))
        if math.isnan(change):
            verdict = "open: no value"
        elif seeds >= needed:
            verdict = "**met**" if reached else "**not met**"
        else:
            verdict = f"open ({seeds} of {needed} seeds; so far {'met' if reached else 'not met'})"
        line.update(change=change, spread=spread, verdict=verdict)
        lines.append(line)
    return lines


def planned_seeds(study: Study) -> dict[str, int]:
    """How many runs (seeds) the study plans for each group."""
    planned: dict[str, int] = {}
    for run in study.runs:
        planned[run.group] = planned.get(run.group, 0) + 1
    return planned


def _per_seed(line: dict[str, Any]) -> str:
    """A goal line's changes by seed, in seed order ("-4.8 / -9.2 / -7.6"; empty without any)."""
    return " / ".join(f"{v:+.1f}" for _, v in sorted(line["seeds"].items()))


def goal_summary(study: Study, results: list[dict[str, Any]]) -> list[str]:
    """One plain line per goal and row it reads (``rmp experiment NAME --list``)."""
    planned = planned_seeds(study)
    lines = []
    for goal in study.report.goals:
        found = goal_lines(goal, results, study, planned)
        if not found:
            lines.append(f"goal  {goal.label} ({goal.describe()}): open, no result yet")
        for line in found:
            change = "" if math.isnan(line["change"]) else f": {line['change']:+.1f} %"
            seeds = _per_seed(line)
            lines.append(f"goal  {goal.label} ({goal.describe()}) -- {line['row'].name}{change}"
                         + (f" (per seed {seeds})" if seeds else "") + f" -> {line['verdict'].strip('*')}")
    return lines


def _goal_section(study: Study, results: list[dict[str, Any]], k: int, planned: dict[str, int]) -> list[str]:
    """The claims the study was run to test, each read off the results (``report.goals``)."""
    if not study.report.goals:
        return []
    lines = ["## Goals", "",
             "What the study was run to show, read off the results below: the change of the row's mean against its "
             "reference's, in % (negative: lower error); where a goal asks for the ranges apart, the mean ± std ranges of "
             "the two must not overlap; per seed: the same seed's run against the reference's.", "",
             "| goal | run | reference | metric | change | per seed | verdict |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for goal in study.report.goals:
        want = goal.describe()
        metric = metric_label(goal.metric, k) + (f", `{goal.subset}`" if goal.subset else "")
        found = goal_lines(goal, results, study, planned)
        if not found:
            lines.append(f"| {goal.label} ({want}) | – | – | {metric} | – | – | open: no result yet |")
        for line in found:
            reference = line["reference"].label if line["reference"] is not None else "–"
            change = "–" if math.isnan(line["change"]) else f"{line['change']:+.1f} % ({line['spread']})"
            seeds = _per_seed(line) or "–"
            lines.append(f"| {goal.label} ({want}) | {line['row'].label} | {reference} | {metric} | {change} | {seeds} | "
                         f"{line['verdict']} |")
    return lines + [""]


def _matching_text(inits: set[str]) -> str:
    """How the study's baselines are matched to RMP, naming only the inits it plans."""
    if "rmp" not in inits:
        return ("No RMP run: every row trains from scratch, so no compute is matched; "
                + ("each trains to its own plateau. " if inits == {"scratch_plateau"} else "each its own budget. "))
    parts = []
    if "scratch" in inits:
        parts.append("`scratch (equal total budget)` trains for RMP's pretraining + fine-tuning budget together (steps × batch: "
                     "the same number of training scenarios seen)")
    if "scratch_time" in inits:
        parts.append("`scratch (equal wall-clock)` for the measured pretraining + fine-tuning time of the RMP run of the same seed "
                     "(a pretraining step costs more than a task step)")
    if "scratch_ft" in inits:
        parts.append("`scratch (fine-tuning budget only)` for the fine-tuning budget alone")
    if "scratch_plateau" in inits:
        parts.append("`scratch (own plateau)` to its own plateau, whatever compute that takes")
    if not parts:
        return "No scratch baseline in this study. "
    return "Compute: " + "; ".join(parts) + ". "


def _data_text(results: list[dict[str, Any]]) -> str:
    """The task data roots of the results (training windows of each), and the pretraining's where it differs."""
    def listed(key: str, count: str) -> str:
        roots = dict.fromkeys((r["data"].get(key), r["data"].get(count)) for r in results if r["data"].get(key))
        return ", ".join(f"`{root}` ({windows:,} training windows)" if windows else f"`{root}`" for root, windows in roots)

    text = listed("root", "train_windows")
    pretrain = {r["data"].get("pretrain_root") for r in results if r["data"].get("pretrain_root")}
    if pretrain - {r["data"]["root"] for r in results}:
        text += f"; pretraining on the train and val splits of {listed('pretrain_root', 'pretrain_train_windows')}"
    return text


def _evaluated_state(results: list[dict[str, Any]]) -> str:
    if all(r["evaluation"].get("checkpoint", "last") == "last" for r in results):
        return "- **Evaluated state**: the last checkpoint of each run (the end of its cosine schedule; nothing picked on validation)."
    return ("- **Evaluated state**: runs trained to a plateau (`budget.plateau`, `scratch (own plateau)`) in their best validated "
            "state (`best.ckpt`: the lowest validation minADE); fixed-budget runs in their last (the end of the cosine schedule).")


def _tables(study: Study, rows: list[Row], results: list[dict[str, Any]], metrics: list[str], k: int, planned: dict[str, int],
            title: str = "Results", suffix: str = "", references: bool = True) -> list[str]:
    """The results table (every row, the constant-velocity rows) and one relative-change table per
    reference of the study."""
    lines = [
        f"## {title}",
        "",
        "| run | n | " + " | ".join(metric_label(m, k) for m in metrics) + " | compute | wall-clock |",
        "| --- | --- | " + " | ".join("---" for _ in metrics) + " | --- | --- |",
    ]
    for row in rows:
        cells = [_format(*row.stats(m)[:2]) for m in metrics]
        steps, wall = row.compute_text()
        count = f"{len(row.results)}/{planned.get(row.name, len(row.results))}"
        lines.append(f"| {row.label} | {count} | " + " | ".join(cells) + f" | {steps} | {wall} |")
    for label, values in _cv_rows(results, metrics):
        cells = [f"{values[m]:.3f}" if m in values else "–" for m in metrics]
        lines.append(f"| {label} | – | " + " | ".join(cells) + " | – | – |")
    lines.append("")
    by_name = {row.name: row for row in rows}
    for ref_label, changes in study.report.references if references else ():
        pairs = []
        for row in rows:
            if dict(changes).get("init") == "rmp" and row.fields["init"] != "rmp":
                continue  # a pretrained reference is for the other pretrained rows
            target = _group_key(reference_fields(row.fields, dict(changes)))
            if target != row.name and target in by_name:
                pairs.append((row, by_name[target]))
        if not pairs:
            continue
        lines += [f"## Relative change {ref_label}{suffix} (%)", "",
                  "Change of the mean in % of the reference's mean (negative: lower error, better). *better* / *worse*: the two "
                  "mean ± std ranges do not overlap; *within noise*: they do.", "",
                  "| run | reference | " + " | ".join(metric_label(m, k) for m in metrics) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in metrics) + " |"]
        for row, reference in pairs:
            cells = []
            for key in metrics:
                change, verdict = relative_change(row, reference, key)
                cells.append("–" if math.isnan(change) else f"{change:+.1f} % ({verdict})")
            lines.append(f"| {row.label} | {reference.label} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


SUBSET_TITLES = {
    "all": "every agent but the ego",
    "followers": "in-lane followers of the ego within 30 m",
    "near_path": "agents whose true future passes within 10 m of the ego's",
    "influenced": "agents the ego influences (followers or near its path)",
    "occluded": "all occluded agents",
    "current_occluded": "agents occluded at the current step",
    "hidden_5": "agents with at least 5 hidden history steps",
    "few_shown": "agents with at most 2 shown history cells",
}


def subset_view(result: dict[str, Any], name: str) -> dict[str, Any]:
    """A result read on one of its ``subsets``: the subset's metrics as the headline, its constant
    velocity (from the shown cells, and the stored velocity) as the references."""
    references = result.get("subsets_constant_velocity") or {}
    view = {**result, "metrics": result["subsets"][name]}
    view["constant_velocity"] = {"agents": "shown_cells", **references.get("shown_cells", {}).get(name, {})}
    if "stored_velocity" in references:
        view["constant_velocity_stored"] = {"agents": "stored_velocity", **references["stored_velocity"].get(name, {})}
    else:
        view.pop("constant_velocity_stored", None)
    return view


def paper_view(result: dict[str, Any]) -> dict[str, Any]:
    """A result read in the RMP paper's convention (``paper``), constant velocity beside it."""
    task = result["evaluation"]["task"]
    return {**result, "metrics": result["paper"],
            "constant_velocity": {"agents": f"paper_{task}", **result.get("paper_constant_velocity", {})}}


def _subset_sections(study: Study, results: list[dict[str, Any]], metrics: list[str], k: int, planned: dict[str, int]) -> list[str]:
    """Where results carry ``subsets`` (the occlusion views): every subset's tables, with the agents
    counted (summed over the views of the split; the same for every run of a seed's data)."""
    with_subsets = [r for r in results if r.get("subsets")]
    if not with_subsets:
        return []
    lines = []
    names = [n for n in SUBSET_TITLES if n in with_subsets[0]["subsets"]] + sorted(set(with_subsets[0]["subsets"]) - set(SUBSET_TITLES))
    for name in names:
        views = [subset_view(r, name) for r in with_subsets]
        count = views[0]["metrics"].get(metrics[0].partition("/")[0], {}).get("num_agents", 0)
        rows = build_rows(views, study)
        lines += _tables(study, rows, views, metrics, k, planned, f"Subset `{name}`: {SUBSET_TITLES.get(name, name)} ({count:,} agents)",
                         f", `{name}`")
    # the same checkpoints scored otherwise on the same agents: given every history cell (occlusion),
    # given the ego at constant velocity instead of its plan (conditional)
    variants = (("subsets_full_history", "The same checkpoints given the full history, subset `{name}` ({count:,} agents; no cell "
                 "hidden: what the occlusion costs each model)", ", `{name}`, full history"),
                ("subsets_counterfactual_plan", "The conditional checkpoints given the ego at constant velocity instead of its plan, "
                 "subset `{name}` ({count:,} agents; the same agents and truths: what the plan itself is worth to each model)",
                 ", `{name}`, constant-velocity plan"))
    for key, title, suffix in variants:
        carrying = [r for r in with_subsets if r.get(key)]
        for name in names if carrying else ():
            views = [{**r, "metrics": r[key][name], "constant_velocity": {}, "constant_velocity_stored": {}} for r in carrying]
            count = views[0]["metrics"].get(metrics[0].partition("/")[0], {}).get("num_agents", 0)
            lines += _tables(study, build_rows(views, study), views, metrics, k, planned, title.format(name=name, count=count),
                             suffix.format(name=name), references=False)
    with_paper = [r for r in with_subsets if r.get("paper")]
    if with_paper:
        views = [paper_view(r) for r in with_paper]
        count = views[0]["metrics"]["rmp_paper"].get("num_agents", 0)
        lines += _tables(study, build_rows(views, study), views, ["rmp_paper/min_ade", "rmp_paper/min_fde"], k, planned,
                         f"The RMP paper's convention: every step of every agent, the given ego included ({count:,} agents; "
                         "given cells count as exact; for reading beside the paper, docs/metrics.md)", ", `rmp_paper`")
    return lines


def focal_metric_value(result: dict[str, Any], key: str) -> float | None:
    """``CONVENTION/NAME`` on the focal agent: a joint model's ``focal_agent`` figures, or the headline
    of a model scored on the focal agent; None for anything else."""
    convention, _, name = key.partition("/")
    if "focal_agent" in result:
        value = result["focal_agent"]["metrics"].get(convention, {}).get(name)
    elif result["evaluation"].get("agents") == "focal":
        value = result["metrics"].get(convention, {}).get(name)
    else:
        return None
    return None if value is None else float(value)


def _focal_section(rows: list[Row], results: list[dict[str, Any]], metrics: list[str], k: int) -> list[str]:
    """Where a joint model is scored on every scored agent next to per-agent models on the focal one:
    every row again on the focal agent, against one constant-velocity row."""
    if not any("focal_agent" in r for r in results):
        return []
    lines = ["## Every model on the focal agent", "",
             "The table above reads each backbone on its own agents: a joint model (scene-level modes) on every scored agent, "
             "the per-agent models on the focal agent, each against constant velocity on that set. Here every row is read on "
             "the focal agent (a joint model's modes scored for that agent alone) against one baseline, so the backbones compare.",
             "", "| run | n | " + " | ".join(metric_label(m, k) for m in metrics) + " |",
             "| --- | --- | " + " | ".join("---" for _ in metrics) + " |"]
    for row in rows:
        cells = []
        for key in metrics:
            values = [v for v in (focal_metric_value(r, key) for r in row.results) if v is not None and math.isfinite(v)]
            cells.append(_format(*mean_std(values)) if values else "–")
        if any(cell != "–" for cell in cells):
            lines.append(f"| {row.label} | {len(row.results)} | " + " | ".join(cells) + " |")
    source = next(r["focal_agent"]["constant_velocity"] for r in results if "focal_agent" in r)
    cells = [f"{source[m.partition('/')[0]][m.partition('/')[2]]:.3f}" if m.partition("/")[2] in source.get(m.partition("/")[0], {})
             else "–" for m in metrics]
    lines += ["| constant velocity (K = 1), focal agents | – | " + " | ".join(cells) + " |", ""]
    return lines


def _scored_text(evaluation: dict[str, Any]) -> str:
    return {
        "conditional": "every agent with a future except the ego, in samples whose ego is not the focal agent (the conditional set, "
                       "for the models trained without the ego's future too)",
        "occluded": "the agents occluded (ray-traced, from the ego) at one or more history steps",
        "conditional_subsets": "every scored agent with a future except the ego, in samples whose ego is not the focal agent, each "
                               "run under its own task mask (the subsets below)",
        "occluded_subsets": f"the scored agents occluded (ray-traced) at one or more history steps, with a shown history cell, "
                            f"over {evaluation.get('views', 1)} observer views of each window (the subsets below)",
    }.get(evaluation["scored"], f"{evaluation['agents']} (the model's own set)")


def _figure_caption(study: Study) -> str:
    spec = study.report
    if spec.figure == "curves":
        return ("Validation minADE (Argoverse convention, the validation batches of each run) against training wall-clock; "
                "RMP's curve starts after its pretraining time. Seconds are estimated as step × the stage's mean seconds per step.")
    what = f"{spec.figure_metric} (mean ± std over seeds)"
    if spec.figure == "lines":
        return f"{what} against {_X_AXES.get(spec.figure_x, (1.0, spec.figure_x))[1]}."
    return f"{what}; vertical broken lines: constant velocity on the same agents (one style per agent set, in the legend)."


# --------------------------------------------------------------------------- figures


def plot_figure(study: Study, results: list[dict[str, Any]], out: Path) -> Path:
    """The study's chart (``study_figure``) saved to ``out`` (PNG)."""
    import matplotlib.pyplot as plt

    fig, _ = study_figure(study, results)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130, bbox_inches="tight")  # the title, long run labels and the legend stay whole
    plt.close(fig)
    return out


def study_figure(study: Study, results: list[dict[str, Any]]):
    """(figure, axes) of a study: bars per row, lines over ``figure_x`` or validation curves, as
    ``report.figure`` says. Rows carry the Markdown table's labels; every line style is in the legend
    (below the axes, so it never hides a bar or a curve); lengths in metres, times in minutes."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    import rmp.plots.common  # noqa: F401  (selects the Agg backend)

    spec = study.report
    handles: list = []
    rows = build_rows(results, study)
    first = results[0]
    stage = "finetune" if "finetune" in first["config"] else next(iter(first["config"]))
    k = int(first["config"][stage]["model"]["num_modes"])
    if spec.figure == "curves":
        fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
        labelled: set[str] = set()
        for result in results:
            points = result.get("curve", {}).get("points") or []
            if not points:
                continue
            init = result["fields"]["init"]
            series = f"{_model_label(result['fields'])}, {INIT_LABELS[init]}"
            seconds = [p[1] / 60 for p in points]
            ax.plot(seconds, [p[2] for p in points], "o-", ms=2.5, lw=1.2, alpha=0.8, color=INIT_COLOURS.get(init),
                    label=None if series in labelled else series)
            labelled.add(series)
            offset = result.get("curve", {}).get("offset_seconds", 0.0)
            if offset:
                ax.axvline(offset / 60, color=INIT_COLOURS.get(init), lw=0.6, ls=":", alpha=0.6)
                if "offset" not in labelled:  # one entry: every such line marks where a fine-tuning began
                    handles.append(Line2D([], [], color=INIT_COLOURS.get(init), lw=0.6, ls=":", label="end of pretraining"))
                    labelled.add("offset")
        handles = ax.get_legend_handles_labels()[0] + handles
        ax.set_xlabel("training wall-clock, pretraining included (min)")
        ax.set_ylabel(f"validation minADE_{k} (m, Argoverse convention)")
    elif spec.figure == "lines":
        fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
        scale, x_label = _X_AXES.get(spec.figure_x, (1.0, f"{spec.figure_x} (value of the run field)"))
        placed = [(row, x) for row in rows if (x := figure_x_value(row, spec.figure_x)) is not None]
        series = line_series([row for row, _ in placed], spec.figure_x)
        x_of = {id(row): x for row, x in placed}
        # one line style per data root: network and benchmark
        styles = {data: ("-", "--", ":", "-.")[index % 4]
                  for index, data in enumerate(dict.fromkeys((row.fields.get("network"), row.fields.get("benchmark")) for row, _ in placed))}
        markers: dict[str, int] = {}  # lines of one init (one colour), e.g. two pretraining masks: a marker each
        for name, members in series.items():
            members = sorted(members, key=lambda r: x_of[id(r)])
            xs = [scale * x_of[id(r)] for r in members]
            stats = [r.stats(spec.figure_metric) for r in members]
            init, data = members[0].fields["init"], (members[0].fields.get("network"), members[0].fields.get("benchmark"))
            marker = "osD^v"[markers.setdefault(f"{init}/{data}", 0) % 5]
            markers[f"{init}/{data}"] += 1
            ax.errorbar(xs, [s[0] for s in stats], yerr=[0 if math.isnan(s[1]) else s[1] for s in stats], marker=marker, capsize=3,
                        label=name, color=INIT_COLOURS.get(init), ls=styles[data])
        handles = ax.get_legend_handles_labels()[0]
        if spec.figure_x in ("fraction", "windows") and placed:  # data sizes: a log axis, a tick at every size run
            ax.set_xscale("log")
            ticks = sorted({scale * x for _, x in placed})
            ax.set_xticks(ticks, [f"{tick:,g}" for tick in ticks])
            ax.minorticks_off()
        ax.set_xlabel(x_label)
        ax.set_ylabel(f"{metric_label(spec.figure_metric, k)} (m, mean ± std over seeds)")
    else:
        labels = [textwrap.fill(row.label, 48) for row in rows]  # the Markdown table's row labels
        lines = sum(label.count("\n") + 1 for label in labels)
        fig, ax = plt.subplots(figsize=(8, 0.2 * lines + 0.25 * len(rows) + 2.2), layout="constrained")
        stats = [row.stats(spec.figure_metric) for row in rows]
        positions = np.arange(len(rows))[::-1]
        ax.barh(positions, [s[0] for s in stats], xerr=[0 if math.isnan(s[1]) else s[1] for s in stats], capsize=3,
                color=[INIT_COLOURS.get(r.fields["init"], "tab:gray") for r in rows])
        ax.set_yticks(positions, labels, fontsize=7.5)
        inits = list(dict.fromkeys(r.fields["init"] for r in rows))
        handles = [Patch(facecolor=INIT_COLOURS.get(init, "tab:gray"), label=INIT_LABELS[init]) for init in inits]
        # one style per constant-velocity row (agent set), each in the legend
        styles = iter([(colour, style) for colour in ("black", "tab:purple", "tab:brown") for style in ("--", "-.", ":")])
        for label, values in _cv_rows(results, [spec.figure_metric]):
            if spec.figure_metric in values:
                colour, style = next(styles, ("black", "--"))
                handles.append(ax.axvline(values[spec.figure_metric], color=colour, ls=style, lw=1, label=label))
        ax.set_xlabel(f"{metric_label(spec.figure_metric, k)} (m), mean ± std over seeds")
    ax.grid(alpha=0.3)
    ax.set_title(textwrap.fill(study.title, 80, break_on_hyphens=False), fontsize=10)
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    return fig, ax


# figure_x: (scale, axis label) of the run fields a "lines" figure can run over
_X_AXES = {
    "fraction": (100.0, "share of the training windows for the task stage (%)"),
    "windows": (1.0, "training windows of the task stage (log scale)"),
    "ratio": (100.0, "pretraining mask ratio (% of the valid cells hidden)"),
}


def figure_x_value(row: Row, axis: str) -> float | None:
    """A row's value on a lines figure's x axis; ``windows``: the task stage's training windows (the
    axis value, else what the run saw: results written before ``fields.windows`` lack it). None: not placed."""
    value = row.fields.get(axis)
    if value is None and axis == "windows":
        value = row.results[0].get("data", {}).get("task_train_windows")
    return None if value is None else float(value)


def line_series(rows: list[Row], axis: str) -> dict[str, list[Row]]:
    """Rows joined into the lines of a figure over ``axis``: one line per recipe (every field but the
    axis and the seed; ``fraction`` and ``windows`` count as one axis, so results of either meet), named
    by model, task, init and network, plus the fields that tell apart two lines of one such name."""
    neutral = {"fraction": None, "windows": None} if axis in ("fraction", "windows") else {axis: None}
    keyed: dict[str, tuple[dict[str, Any], list[Row]]] = {}
    for row in rows:
        # results written before an axis existed lack it: its value then
        fields = {k: v for k, v in {"anchor": True, "network": None, "benchmark": None, **row.fields, **neutral}.items()
                  if k != "seed"}
        keyed.setdefault(json.dumps(fields, sort_keys=True, default=str), (fields, []))[1].append(row)
    named: dict[str, list[tuple[dict[str, Any], list[Row]]]] = {}
    for fields, members in keyed.values():
        named.setdefault(_series_label(fields), []).append((fields, members))
    series: dict[str, list[Row]] = {}
    for label, entries in named.items():
        keys = list(dict.fromkeys(k for fields, _ in entries for k in fields))
        differing = [k for k in keys if len({json.dumps(fields.get(k), default=str) for fields, _ in entries}) > 1]
        for fields, members in entries:
            extra = ", ".join(f"{k} {fields.get(k)}" for k in differing)
            series[f"{label} ({extra})" if extra else label] = members
    return series


def _series_label(fields: dict[str, Any]) -> str:
    label = f"{_model_label(fields)}, {fields['task']}, {INIT_LABELS[fields['init']]}"
    label += f", network {fields['network']}" if fields.get("network") is not None else ""
    return label + (f", benchmark {fields['benchmark']}" if fields.get("benchmark") is not None else "")


def _model_label(fields: dict[str, Any]) -> str:
    return MODEL_LABELS.get(fields["model"], fields["model"])


def write_report(study: Study, results_dir: Path, report_dir: Path) -> tuple[Path, Path | None]:
    """``REPORT_DIR/NAME.md`` and ``REPORT_DIR/NAME.png`` from the JSONs in ``results_dir``."""
    results = load_results(results_dir, study.name)
    if not results:
        raise ValueError(f"{results_dir}: no result JSONs of study {study.name!r}; run `rmp experiment {study.name}` first")
    quick = [r["run"] for r in results if r.get("quick")]
    if quick and not study.quick:
        raise ValueError(f"{results_dir}: holds quick-mode results ({quick[:3]}); quick results never go into a study's report")
    report_dir.mkdir(parents=True, exist_ok=True)
    figure = plot_figure(study, results, report_dir / f"{study.name}.png")
    markdown = report_dir / f"{study.name}.md"
    markdown.write_text(render_markdown(study, results, figure.name))
    return markdown, figure

