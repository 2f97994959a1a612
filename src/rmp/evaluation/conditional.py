"""Conditional prediction scored where the ego's plan can matter: the agents it influences apart from
the rest, the motion model of the same recipe on the same agents, and the RMP paper's figures beside.

``evaluate_conditional_subsets`` runs a checkpoint under its own task mask (``conditional``: the
ego's future is given; ``motion``: it is not) over a split and scores these agent sets, the same for
every model (a function of the data only):

==============  ====================================================================================
subset          the scored agents with a future, other than the ego, in samples whose ego is not the
                focal agent (the conditional set), that ...
==============  ====================================================================================
all             (all of them)
followers       follow the ego in its lane within 30 m at the last history step (SUMO ``--ego
                interacting`` caches store it as ``follows_ego``, from the simulator's lanes; for any
                other cache, the real datasets included, ``geometric_followers`` tells them from the
                agents' boxes alone)
near_path       have a true future path passing within 10 m of the ego's true future path
influenced      are followers or near_path
==============  ====================================================================================

The reference (K = 1) is constant velocity from the shown cells (``shown_cells``); the ego's given
future changes nothing there. ``paper`` holds the RMP paper's figures of the same checkpoint
(``rmp.metrics.paper_displacement``: every step of every agent, the given ego included).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from rmp.data.sumo.egos import FOLLOW_DISTANCE  # SUMO's in-lane rule: metres from a follower's front to the ego's rear
from rmp.evaluation.occlusion import shown_cell_velocity
from rmp.evaluation.subsets import SubsetScores
from rmp.metrics import paper_displacement
from rmp.models.registry import is_joint

SUBSETS = ("all", "followers", "near_path", "influenced")
NEAR_PATH = 10.0  # metres between the two true future paths (any step of one to any step of the other)
LANE_HALF_WIDTH = 1.75  # metres: half a 3.5 m lane, the most a follower's centre sits off the ego's line
SAME_HEADING = math.radians(30.0)


def geometric_followers(states: torch.Tensor, valid: torch.Tensor, agent_type: torch.Tensor, ego: torch.Tensor,
                        history_steps: torch.Tensor) -> torch.Tensor:
    """[B, N] bool: the agents that follow the ego in its lane at the last history step, told from the
    boxes alone (no lane ids, so any dataset): a vehicle or cyclist heading within 30 degrees of the
    ego's, behind it along their mean heading, its front at most ``FOLLOW_DISTANCE`` from the ego's
    rear, and at most ``LANE_HALF_WIDTH`` across from it. The mean heading is the direction of the
    chord between two cars on one circular lane, so a follower on a bend stays on the ego's line.
    ``states`` [B, N, T, F] (scene frame), ``valid`` [B, N, T], ``agent_type`` [B, N], ``ego`` [B] rows,
    ``history_steps`` [B]. Checked against SUMO's lane-based labels: ``benchmarks/follower_rule.py``."""
    from rmp.scenario import HEADING, LENGTH, X, Y, AgentType

    rows = torch.arange(states.shape[0], device=states.device)
    now = (history_steps - 1).clamp(min=0)
    cells, present = states[rows, :, now], valid[rows, :, now]  # [B, N, F], [B, N]
    own = cells[rows, ego]  # [B, F]
    turn = torch.remainder(cells[..., HEADING] - own[:, None, HEADING] + math.pi, 2 * math.pi) - math.pi  # [B, N]
    mean = own[:, None, HEADING] + turn / 2
    dx, dy = own[:, None, X] - cells[..., X], own[:, None, Y] - cells[..., Y]
    along = dx * torch.cos(mean) + dy * torch.sin(mean)  # > 0: the agent is behind the ego
    across = -dx * torch.sin(mean) + dy * torch.cos(mean)
    gap = along - (own[:, None, LENGTH] + cells[..., LENGTH]) / 2  # follower's front to the ego's rear
    kind = (agent_type == int(AgentType.VEHICLE)) | (agent_type == int(AgentType.CYCLIST))
    follows = present & present[rows, ego][:, None] & kind & (turn.abs() < SAME_HEADING) & (along > 0) & (gap <= FOLLOW_DISTANCE)
    follows = follows & (across.abs() <= LANE_HALF_WIDTH)
    follows[rows, ego] = False
    return follows


def path_distance(truth: torch.Tensor, valid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    """[B, N] the least distance between each agent's valid future positions and the ego's (inf where
    either has none). ``truth`` [B, N, Tf, 2], ``valid`` [B, N, Tf], ``ego`` [B] row indices."""
    rows = torch.arange(truth.shape[0], device=truth.device)
    ego_path, ego_valid = truth[rows, ego], valid[rows, ego]  # [B, Tf, 2], [B, Tf]
    pairs = torch.linalg.vector_norm(truth[:, :, :, None] - ego_path[:, None, None], dim=-1)  # [B, N, Tf, Tf]
    usable = valid[:, :, :, None] & ego_valid[:, None, None]
    return pairs.masked_fill(~usable, float("inf")).flatten(2).amin(dim=-1)


def subset_masks(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The agent sets of ``SUBSETS`` ([B, N'] bool) from ``predict_step`` output and its batch."""
    ego = batch["ego_index"]
    rows = out["truth"].shape[1]
    base = out["agents"] & out["has_future"] & (ego != 0)[:, None]  # samples whose ego is the focal: none
    inside = ego < rows
    base[inside.nonzero().squeeze(1), ego[inside]] = False  # the ego itself is never scored
    base = base & inside[:, None]
    near = path_distance(out["truth"], out["valid"], ego.clamp(max=rows - 1)) <= NEAR_PATH
    if "follows_ego" in batch:  # the simulator's lanes
        followers = batch["follows_ego"][:, :rows]
    else:
        followers = geometric_followers(batch["agent_states"], batch["agent_valid"], batch["agent_type"],
                                        ego.clamp(max=batch["agent_states"].shape[1] - 1), batch["history_steps"])[:, :rows]
    return {"all": base, "followers": base & followers, "near_path": base & near, "influenced": base & (followers | near)}


PLANS = ("true", "constant_velocity")


def constant_velocity_plan(batch: dict[str, torch.Tensor], time_step: float) -> dict[str, torch.Tensor]:
    """``batch`` with the ego's future replaced by constant velocity from its last history cell (the
    position moved by the stored velocity; heading, velocity and size held): a plan that says nothing
    the history does not. Only the ego's row changes; the ego is never scored. ``time_step``: seconds."""
    from rmp.scenario import VX, VY, X, Y

    states, valid = batch["agent_states"].clone(), batch["agent_valid"].clone()
    rows = torch.arange(states.shape[0])
    ego, history, total = batch["ego_index"], batch["history_steps"], states.shape[2]
    if not bool((history == history[0]).all()):
        raise ValueError("constant_velocity_plan: every scene of a batch needs the same history length")
    h = int(history[0])
    last = states[rows, ego, h - 1]  # [B, F]
    seen = valid[rows, ego, h - 1]  # [B]
    ahead = torch.arange(1, total - h + 1, dtype=states.dtype) * time_step  # [Tf] s
    future = last[:, None].expand(-1, total - h, -1).clone()  # [B, Tf, F]
    future[..., X] = last[:, None, X] + last[:, None, VX] * ahead
    future[..., Y] = last[:, None, Y] + last[:, None, VY] * ahead
    keep = ~seen  # an ego unseen at the last history step keeps its future
    future[keep] = states[rows[keep], ego[keep], h:]
    states[rows, ego, h:] = future
    valid[rows, ego, h:] = torch.where(keep[:, None], valid[rows, ego, h:], True)
    return {**batch, "agent_states": states, "agent_valid": valid}


def evaluate_conditional_subsets(checkpoint: str | Path, data_root: str | Path, split: str = "test",
                                 batch_size: int = 64, plan: str = "true") -> dict[str, Any]:
    """A task checkpoint under its own task mask over ``DATA_ROOT/SPLIT``, on ``SUBSETS``. ``plan``:
    the ego's future a conditional model is given, ``true`` or ``constant_velocity``
    (``constant_velocity_plan``: a counterfactual that tells how much of a gain the plan carries).

    Returns ``{"subsets": {SUBSET: {CONVENTION: metrics}}, "constant_velocity": {"shown_cells": {SUBSET:
    {CONVENTION: metrics}}}, "paper": {"model": figures, "shown_cells": figures}, "task": ..., "scenarios": N,
    "followers_known": bool, "followers_rule": "simulator" | "geometric"}`` (``followers_known``: the
    simulator's lane labels were read; otherwise ``geometric_followers`` told the followers)."""
    from rmp.data.loader import ScenarioDataset, make_loader
    from rmp.training.checkpoints import load_module

    if plan not in PLANS:
        raise ValueError(f"plan must be one of {PLANS}, got {plan!r}")
    module = load_module(checkpoint)
    config = module.config
    if config["stage"] == "pretrain":
        raise ValueError(f"{checkpoint}: a pretraining checkpoint; evaluate a finetune or scratch run")
    module.eval()
    dataset = ScenarioDataset(Path(data_root) / split, config["data"]["max_agents"], config["data"]["max_polylines"])
    k, joint = int(config["model"]["num_modes"]), is_joint(config["model"]["name"])
    scores = SubsetScores(SUBSETS, k, joint, float(config["eval"]["miss_threshold"]), ("shown_cells",))
    paper: dict[str, list[tuple[float, float, int]]] = {"model": [], "shown_cells": []}
    followers_known = False
    with torch.no_grad():
        for index, batch in enumerate(make_loader(dataset, batch_size, shuffle=False)):
            given = constant_velocity_plan(batch, dataset.time_step) if plan == "constant_velocity" else batch
            out = module.predict_step(given, index)
            followers_known = followers_known or "follows_ego" in batch
            rows = out["truth"].shape[1]
            reference = shown_cell_velocity(module.masker(batch, epoch=0), dataset.future_steps)[:, :, :rows]
            # the agent sets from the true data (near_path reads the ego's true future), whatever the plan
            h = int(batch["history_steps"][0])
            truth = {"truth": batch["agent_states"][:, :rows, h:, :2], "valid": batch["agent_valid"][:, :rows, h:]}
            scores.update(out, subset_masks({**out, **truth}, batch), {"shown_cells": reference})
            # the paper's agents: every agent with a future, the given ego included
            for name, prediction in (("model", out["prediction"]), ("shown_cells", reference)):
                paper[name].append(_paper_terms(prediction, out))
    subsets, references = scores.compute()
    return {"subsets": subsets, "constant_velocity": references, "task": config["mask"]["task"], "scenarios": len(dataset),
            "paper": {name: _paper_mean(parts) for name, parts in paper.items()}, "followers_known": followers_known,
            "followers_rule": "simulator" if followers_known else "geometric", "plan": plan,
            "definitions": {"near_path": NEAR_PATH, "follow_distance": FOLLOW_DISTANCE}}


def _paper_terms(prediction: torch.Tensor, out: dict[str, torch.Tensor]) -> tuple[float, float, int]:
    """(summed minADE, summed minFDE, agents) of the paper's definition on one batch."""
    figures = paper_displacement(prediction, out["truth"], out["valid"], out["history_valid"], out["given"], out["has_future"])
    count = figures["num_agents"]
    return (figures["min_ade"] * count, figures["min_fde"] * count, count) if count else (0.0, 0.0, 0)


def _paper_mean(parts: list[tuple[float, float, int]]) -> dict[str, float]:
    count = sum(part[2] for part in parts)
    if count == 0:
        return {"num_agents": 0}
    return {"min_ade": sum(part[0] for part in parts) / count, "min_fde": sum(part[1] for part in parts) / count,
            "num_agents": count}
