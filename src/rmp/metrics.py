"""Motion-prediction metrics as torchmetrics: minADE_K, minFDE_K, MR_K, brier-minFDE_K, and the
scene-level (joint) minADE / minFDE / MR / brier-minFDE where one mode is chosen for all agents of a
scene (Argoverse 2's multi-world metrics).

Inputs to every ``update``: ``prediction`` [B, K, N, Tf, 2] (future steps, metres), ``probability``
[B, K] (one distribution per scene) or [B, N, K] (per agent) or None (modes in given order,
uniform), ``target`` [B, N, Tf, 2], ``valid`` [B, N, Tf] and optionally ``agent_mask`` [B, N] (the
agents to score: the focal one, the scored ones, all valid...). An agent counts if it is selected and
has at least one valid future step. With an ego prediction (N = 1) and N > 1 targets, row 0 is used.

Partially valid futures: ADE is the mean over the valid steps, FDE the error at the *last valid*
step, the nuScenes miss test the max over valid steps. Both official tools assume full futures, so
on full futures these are exactly their numbers.

Top-K: the K most probable modes, probabilities renormalised over them (as argoverse-api's
``get_pruned_guesses``). Ties: the argoverse convention keeps the given order (stable sort), the
nuScenes one puts the *last* index first, as the devkit's ``np.flip(probabilities.argsort())`` does
when every probability is equal (a model without probabilities). On a partial tie the devkit's order
is numpy's unstable sort's (it varies with numpy version and CPU), so no implementation can promise
its choice there; softmax outputs of a trained model practically never tie.
``k`` above the number of modes uses all of them (as nuScenes' ``desired_number_of_modes``).
NaN or infinite values in cells that are not valid (padding) are masked out, never multiplied.
A non-finite *prediction* (NaN or inf at a valid future step of any mode, or in the agent's mode
probabilities: a broken network) is a miss in every MR and makes minADE / minFDE / brier-minFDE
infinite, never NaN beside an MR of 0; ``nonfinite`` counts such scored agents (joint metrics: a
scene with one is a miss for each of its scored agents and infinite for the scene values).

Official sets (``official_metrics``; ``motion_metrics`` adds them by default, so ``rmp evaluate``
reports each benchmark's own k whatever K the model has):

* argoverse: ``min_ade_1``, ``min_fde_1``, ``mr_1``, ``min_ade_6``, ``min_fde_6``, ``mr_6``,
  ``brier_min_fde_6`` (Argoverse 1 and 2 leaderboards at K = 1 and 6);
* nuscenes: ``min_ade_5``, ``min_ade_10``, ``miss_rate_2_5``, ``miss_rate_2_10``, ``min_fde_1``
  (the prediction challenge's MinADE_5 / MinADE_10 / MissRateTopK_2_5 / _10 / MinFDE_1; its
  off-road rate needs the raster map and is not computed).

Conventions (``convention=``):

* ``'argoverse'`` (argoverse-api ``compute_forecasting_metrics``): best = argmin_k FDE_k (first in
  probability order on ties); minFDE = FDE_best, minADE = ADE_best (the *same* mode);
  miss = FDE_best > 2.0 m; brier-minFDE = FDE_best + (1 - p_best)^2.
* ``'nuscenes'`` (nuscenes-devkit ``MinADEK``, ``MinFDEK``, ``MissRateTopK``): minADE = min_k ADE_k
  and minFDE = min_k FDE_k, independently; miss = min_k max_t ||pred_kt - gt_t|| >= 2.0 m (every
  top-K mode strays at least ``miss_threshold`` somewhere; nuScenes uses ``>=``); brier-minFDE, not a
  nuScenes metric, uses the argoverse formula on the min-FDE mode.
* ``'nuscenes_keyframes'`` (``build_metrics``): the nuScenes rules and official set (k = 5, 10,
  MR at 2 m) on the prediction challenge's 12 keyframes (2 Hz, 0.5-6 s after "now") only, as its
  leaderboard scores; on a 10 Hz grid (ScenarioNet's nuScenes conversion) the plain ``'nuscenes'``
  convention scores all 60 interpolated steps, which is kinder (an error that grows over the horizon
  averages over more early steps).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torchmetrics import Metric, MetricCollection

Convention = Literal["argoverse", "nuscenes"]


def top_k_modes(
    prediction: torch.Tensor, probability: torch.Tensor | None, k: int, ties: Literal["first", "last"] = "first"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` most probable modes of each agent.

    ``prediction`` [B, K, N, T, 2], ``probability`` [B, K], [B, N, K] or None. Returns predictions
    [B, k', N, T, 2] sorted by probability (per agent) and renormalised probabilities [B, N, k'],
    k' = min(k, K). ``ties``: among equal probabilities the first index comes first (argoverse) or
    the last one (nuScenes: ``np.flip(argsort(p))``).
    """
    batch, modes, agents = prediction.shape[:3]
    k = min(k, modes)
    if probability is None:
        probability = prediction.new_full((batch, agents, modes), 1.0 / modes)
    elif probability.ndim == 2:
        probability = probability[:, None, :].expand(batch, agents, modes)  # [B, N, K]
    if probability.shape != (batch, agents, modes):
        raise ValueError(f"probability has shape {tuple(probability.shape)}, expected [B, K] or [B, N, K] = {(batch, agents, modes)}")
    if ties == "first":
        order = torch.sort(probability.float(), dim=-1, descending=True, stable=True).indices[..., :k]  # [B, N, k]
    elif ties == "last":  # ascending stable sort, reversed: equal values come last index first
        order = torch.sort(probability.float(), dim=-1, stable=True).indices.flip(-1)[..., :k]
    else:
        raise ValueError(f"ties must be 'first' or 'last', got {ties!r}")
    picked = probability.float().gather(-1, order)  # [B, N, k]
    picked = picked / picked.sum(-1, keepdim=True).clamp(min=1e-12)
    index = order.permute(0, 2, 1)[..., None, None].expand(-1, -1, -1, *prediction.shape[3:])  # [B, k, N, T, 2]
    return prediction.gather(1, index), picked


def displacement_errors(
    prediction: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per mode and agent, over the valid steps: ADE, FDE (last valid step), max pointwise error.

    ``prediction`` [B, K, N, T, 2], ``target`` [B, N, T, 2], ``valid`` [B, N, T]. Returns ``ade``,
    ``fde``, ``max_error`` [B, K, N] (metres) and ``has_valid`` [B, N].
    """
    valid = valid.bool()
    distance = torch.linalg.vector_norm(prediction.float() - target[:, None].float(), dim=-1)  # [B, K, N, T]
    # masked_fill, not multiplication: NaN * 0 is NaN, and padded cells may hold NaN
    distance = distance.masked_fill(~valid[:, None], 0.0)
    counts = valid.sum(-1)  # [B, N]
    ade = distance.sum(-1) / counts.clamp(min=1)[:, None]  # [B, K, N]
    steps = torch.arange(valid.shape[-1], device=valid.device)
    last = torch.where(valid, steps, -1).amax(-1).clamp(min=0)  # [B, N]
    fde = distance.gather(-1, last[:, None, :, None].expand(-1, distance.shape[1], -1, 1)).squeeze(-1)  # [B, K, N]
    max_error = distance.amax(-1)  # [B, K, N]
    return ade, fde, max_error, counts > 0


def selected_agents(has_valid: torch.Tensor, agent_mask: torch.Tensor | None) -> torch.Tensor:
    """[B, N] agents to score: selected by ``agent_mask`` (all when None) and with a valid future step."""
    return has_valid if agent_mask is None else has_valid & agent_mask.bool()


def agent_set(which: str, scored: torch.Tensor, has_future: torch.Tensor) -> torch.Tensor:
    """[B, N] the agents a benchmark scores: ``focal`` (row 0), ``scored`` or ``all``, each with a future."""
    if which == "focal":
        agents = torch.zeros_like(has_future)
        agents[:, 0] = True
    elif which == "scored":
        agents = scored.bool()
    elif which == "all":
        agents = has_future
    else:
        raise ValueError(f"eval.agents must be focal, scored or all, got {which!r}")
    return agents & has_future


def _match_agents(
    prediction: torch.Tensor,
    probability: torch.Tensor | None,
    target: torch.Tensor,
    valid: torch.Tensor,
    agent_mask: torch.Tensor | None,
) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """An ego prediction (N = 1) is scored against the focal row 0 of the targets."""
    decoded = prediction.shape[2]
    if target.shape[1] == decoded:
        return probability, target, valid, agent_mask
    if decoded != 1:
        raise ValueError(f"prediction has {decoded} agents, target {target.shape[1]}")
    if probability is not None and probability.ndim == 3:
        probability = probability[:, :1]
    return probability, target[:, :1], valid[:, :1], None if agent_mask is None else agent_mask[:, :1]


def nonfinite_agents(prediction: torch.Tensor, probability: torch.Tensor | None, valid: torch.Tensor) -> torch.Tensor:
    """[B, N] agents whose prediction is not finite: NaN or inf at a valid step of any mode, or in
    their mode probabilities. ``prediction`` [B, K, N, T, 2], ``probability`` [B, K], [B, N, K] or
    None, ``valid`` [B, N, T]."""
    broken = (~torch.isfinite(prediction).all(-1) & valid.bool()[:, None]).any(-1).any(1)  # [B, N]
    if probability is not None:
        finite = torch.isfinite(probability).all(-1)  # [B] or [B, N]
        broken = broken | ~(finite[:, None] if probability.ndim == 2 else finite)
    return broken


class _DisplacementMetric(Metric):
    """Mean of a per-agent value over the scored agents; subclasses say what the value is."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False
    broken_value = math.inf  # the value of an agent whose prediction is not finite (a miss rate: 1)

    def __init__(self, k: int = 6, convention: Convention = "argoverse", miss_threshold: float = 2.0, **kwargs):
        super().__init__(**kwargs)
        if convention not in ("argoverse", "nuscenes"):
            raise ValueError(f"convention must be 'argoverse' or 'nuscenes', got {convention!r}")
        self.k = k
        self.convention: Convention = convention
        self.miss_threshold = miss_threshold
        self.add_state("total", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.int64), dist_reduce_fx="sum")

    def update(
        self,
        prediction: torch.Tensor,
        probability: torch.Tensor | None,
        target: torch.Tensor,
        valid: torch.Tensor,
        agent_mask: torch.Tensor | None = None,
    ) -> None:
        probability, target, valid, agent_mask = _match_agents(prediction, probability, target, valid, agent_mask)
        broken = nonfinite_agents(prediction, probability, valid)  # [B, N]
        prediction, probability = top_k_modes(prediction, probability, self.k, self.ties)  # [B, k, N, T, 2], [B, N, k]
        ade, fde, max_error, has_valid = displacement_errors(prediction, target, valid)  # [B, k, N]
        value, scored = self._values(ade, fde, max_error, probability, selected_agents(has_valid, agent_mask))
        value = value.masked_fill(broken, self.broken_value)  # NaN never reaches the sum
        self.total += value[scored].double().sum()
        self.count += scored.sum()

    @property
    def ties(self) -> Literal["first", "last"]:
        return "last" if self.convention == "nuscenes" else "first"

    def _values(
        self, ade: torch.Tensor, fde: torch.Tensor, max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _best_by_fde(self, fde: torch.Tensor) -> torch.Tensor:
        return fde.argmin(dim=1, keepdim=True)  # [B, 1, N], first minimum in probability order

    def compute(self) -> torch.Tensor:
        if self.count == 0:
            return torch.tensor(float("nan"))
        return (self.total / self.count).float()


class MinADE(_DisplacementMetric):
    """minADE_K (metres): argoverse - ADE of the min-FDE mode; nuscenes - min over modes of ADE."""

    def _values(
        self, ade: torch.Tensor, fde: torch.Tensor, max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.convention == "argoverse":
            return ade.gather(1, self._best_by_fde(fde)).squeeze(1), scored  # [B, N]
        return ade.amin(dim=1), scored


class MinFDE(_DisplacementMetric):
    """minFDE_K (metres): min over the top-K modes of the error at the last valid step."""

    def _values(
        self, ade: torch.Tensor, fde: torch.Tensor, max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return fde.amin(dim=1), scored  # [B, N]


class MissRate(_DisplacementMetric):
    """MR_K: argoverse - minFDE > threshold; nuscenes - every top-K mode has max error >= threshold."""

    higher_is_better = False
    broken_value = 1.0

    def _values(
        self, ade: torch.Tensor, fde: torch.Tensor, max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.convention == "argoverse":
            return (fde.amin(dim=1) > self.miss_threshold).double(), scored  # [B, N]
        return (max_error.amin(dim=1) >= self.miss_threshold).double(), scored


class BrierMinFDE(_DisplacementMetric):
    """brier-minFDE_K (metres): minFDE + (1 - p)^2, p the renormalised top-K probability of the min-FDE mode."""

    def _values(
        self, ade: torch.Tensor, fde: torch.Tensor, max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        best = self._best_by_fde(fde)  # [B, 1, N]
        best_probability = probability.gather(-1, best.permute(0, 2, 1)).squeeze(-1)  # [B, N]
        return fde.gather(1, best).squeeze(1) + (1.0 - best_probability) ** 2, scored


class NonFinite(_DisplacementMetric):
    """How many scored agents have a non-finite prediction (``nonfinite_agents``, over all modes):
    a count, not a mean. Each is a miss in every MR and makes the displacement metrics infinite."""

    def update(
        self,
        prediction: torch.Tensor,
        probability: torch.Tensor | None,
        target: torch.Tensor,
        valid: torch.Tensor,
        agent_mask: torch.Tensor | None = None,
    ) -> None:
        probability, target, valid, agent_mask = _match_agents(prediction, probability, target, valid, agent_mask)
        scored = selected_agents(valid.bool().any(-1), agent_mask)  # [B, N]
        self.total += (nonfinite_agents(prediction, probability, valid) & scored).sum()
        self.count += scored.sum()

    def compute(self) -> torch.Tensor:
        return self.total.float()


class _JointDisplacementMetric(_DisplacementMetric):
    """Scene-level: one mode (a "world") for all scored agents of a scene.

    Per mode, ADE_k and FDE_k are the means over the scene's scored agents (av2's ``compute_world_ade``
    / ``compute_world_fde``); the scene's best world is the one with the least mean FDE.
    ``probability`` must be one distribution per scene [B, K]. Subclasses say what the value is and
    what it is averaged over (scenes with a scored agent, or the scored agents themselves).
    """

    def update(
        self,
        prediction: torch.Tensor,
        probability: torch.Tensor | None,
        target: torch.Tensor,
        valid: torch.Tensor,
        agent_mask: torch.Tensor | None = None,
    ) -> None:
        if probability is not None and probability.ndim != 2:
            raise ValueError(f"joint metrics need one mode distribution per scene [B, K], got {tuple(probability.shape)}")
        if prediction.shape[2] != target.shape[1]:  # no broadcasting of one agent's modes over the scene
            raise ValueError(f"joint metrics need a prediction for every agent: prediction has {prediction.shape[2]} agents, "
                             f"target {target.shape[1]}")
        broken = nonfinite_agents(prediction, probability, valid)  # [B, N]
        prediction, probability = top_k_modes(prediction, probability, self.k, self.ties)  # [B, k, N, T, 2], [B, N, k]
        ade, fde, max_error, has_valid = displacement_errors(prediction, target, valid)  # [B, k, N]
        scored = selected_agents(has_valid, agent_mask)  # [B, N]
        agents = scored.sum(-1, keepdim=True).clamp(min=1)  # [B, 1]
        # where, not a product with the mask: an agent that is not scored may hold NaN
        scene_ade = torch.where(scored[:, None], ade, 0.0).sum(-1) / agents  # [B, k]
        scene_fde = torch.where(scored[:, None], fde, 0.0).sum(-1) / agents  # [B, k]
        world = scene_fde.argmin(dim=1, keepdim=True)  # [B, 1], first minimum in probability order
        value, counted = self._joint_values(scene_ade, scene_fde, world, fde, max_error, probability[:, 0], scored)
        broken_scene = (broken & scored).any(-1)  # [B]: the scene's joint prediction is not finite
        value = value.masked_fill(broken_scene if value.ndim == 1 else broken_scene[:, None], self.broken_value)
        self.total += value[counted].double().sum()
        self.count += counted.sum()

    def _joint_values(
        self, scene_ade: torch.Tensor, scene_fde: torch.Tensor, world: torch.Tensor, fde: torch.Tensor,
        max_error: torch.Tensor, probability: torch.Tensor, scored: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``scene_ade`` / ``scene_fde`` [B, k], ``world`` [B, 1] (the least mean FDE), ``fde`` /
        ``max_error`` [B, k, N], ``probability`` [B, k] (renormalised top-k), ``scored`` [B, N] ->
        (value, which values count), both [B] (per scene) or [B, N] (per agent)."""
        raise NotImplementedError


class JointMinADE(_JointDisplacementMetric):
    """Scene-level minADE_K: argoverse - the mean ADE of the mode with least mean FDE; nuscenes - min over modes."""

    def _joint_values(self, scene_ade, scene_fde, world, fde, max_error, probability, scored):
        if self.convention == "argoverse":
            return scene_ade.gather(1, world).squeeze(1), scored.any(-1)
        return scene_ade.amin(dim=1), scored.any(-1)


class JointMinFDE(_JointDisplacementMetric):
    """Scene-level minFDE_K: min over modes of the mean FDE of the scene's scored agents."""

    def _joint_values(self, scene_ade, scene_fde, world, fde, max_error, probability, scored):
        return scene_fde.amin(dim=1), scored.any(-1)


class JointMissRate(_JointDisplacementMetric):
    """Scene-level MR_K, per agent (av2 multi-world ``actorMR``, from ``compute_world_misses``): the
    share of all scored agents that miss in their scene's best world (least mean FDE). A miss is the
    convention's test on that world: argoverse FDE > threshold, nuscenes max error >= threshold."""

    broken_value = 1.0

    def _joint_values(self, scene_ade, scene_fde, world, fde, max_error, probability, scored):
        index = world[..., None].expand(-1, 1, fde.shape[-1])  # [B, 1, N]
        if self.convention == "argoverse":
            missed = fde.gather(1, index).squeeze(1) > self.miss_threshold
        else:
            missed = max_error.gather(1, index).squeeze(1) >= self.miss_threshold
        return missed.double(), scored  # [B, N]


class JointBrierMinFDE(_JointDisplacementMetric):
    """Scene-level brier-minFDE_K (av2 ``compute_world_brier_fde`` of the best world): the best
    world's mean FDE + (1 - p)^2, p its renormalised top-K probability; the mean over scenes."""

    def _joint_values(self, scene_ade, scene_fde, world, fde, max_error, probability, scored):
        value = scene_fde.gather(1, world).squeeze(1) + (1.0 - probability.gather(1, world).squeeze(1)) ** 2
        return value, scored.any(-1)


OFFICIAL: dict[str, tuple[tuple[str, type, int], ...]] = {
    "argoverse": (("min_ade_1", MinADE, 1), ("min_fde_1", MinFDE, 1), ("mr_1", MissRate, 1),
                  ("min_ade_6", MinADE, 6), ("min_fde_6", MinFDE, 6), ("mr_6", MissRate, 6),
                  ("brier_min_fde_6", BrierMinFDE, 6)),
    "nuscenes": (("min_ade_5", MinADE, 5), ("min_ade_10", MinADE, 10), ("miss_rate_2_5", MissRate, 5),
                 ("miss_rate_2_10", MissRate, 10), ("min_fde_1", MinFDE, 1)),
}


def official_metrics(convention: Convention = "argoverse", miss_threshold: float = 2.0) -> dict[str, Metric]:
    """The benchmark's own metric set at its own k (see the module docstring); a model with fewer
    modes than a k is scored on all of its modes there, as the nuScenes devkit does."""
    if convention not in OFFICIAL:
        raise ValueError(f"convention must be one of {sorted(OFFICIAL)}, got {convention!r}")
    return {name: kind(k, convention, miss_threshold) for name, kind, k in OFFICIAL[convention]}


def motion_metrics(
    k: int = 6, convention: Convention = "argoverse", joint: bool = False, miss_threshold: float = 2.0,
    *, official: bool = True,
) -> dict[str, Metric]:
    """The usual set at the model's K, named ``min_ade``, ``min_fde``, ``mr``, ``brier_min_fde``
    (+ ``joint_min_ade``, ``joint_min_fde``, ``joint_mr``, ``joint_brier_min_fde`` with ``joint``), and
    with ``official`` the benchmark's own set beside it; ``nonfinite`` counts the scored agents whose
    prediction is not finite (0 for a sound network)."""
    metrics: dict[str, Metric] = {
        "min_ade": MinADE(k, convention, miss_threshold),
        "min_fde": MinFDE(k, convention, miss_threshold),
        "mr": MissRate(k, convention, miss_threshold),
        "brier_min_fde": BrierMinFDE(k, convention, miss_threshold),
        "nonfinite": NonFinite(k, convention, miss_threshold),
    }
    if joint:
        metrics["joint_min_ade"] = JointMinADE(k, convention, miss_threshold)
        metrics["joint_min_fde"] = JointMinFDE(k, convention, miss_threshold)
        metrics["joint_mr"] = JointMissRate(k, convention, miss_threshold)
        metrics["joint_brier_min_fde"] = JointBrierMinFDE(k, convention, miss_threshold)
    if official:
        metrics.update(official_metrics(convention, miss_threshold))
    return metrics


# ----------------------------------------------------------------------------- the RMP paper's conditional figures


def paper_displacement(
    prediction: torch.Tensor, target: torch.Tensor, future_valid: torch.Tensor, history_valid: torch.Tensor,
    given: torch.Tensor, selection: torch.Tensor,
) -> dict[str, float]:
    """minADE / minFDE as the RMP authors' conditional stage computes them, for reading our numbers
    beside the paper's (``--convention rmp_paper``); not a benchmark's definition.

    There the error is averaged over every step of every agent, the history and the given ego
    included. Here the cells a model is given count as reproduced exactly: an agent's ADE of mode k
    is its summed future error over *all* its valid steps, history ones included (``history_valid``
    [B, N] counts them), and an agent whose future is ``given`` [B, N] (the ego under conditional
    prediction) scores 0; minADE is the minimum over modes per agent, minFDE the endpoint error of
    the best mode by endpoint. ``prediction`` [B, K, N, Tf, 2], ``target`` [B, N, Tf, 2],
    ``future_valid`` [B, N, Tf], ``selection`` [B, N] (the agents scored, the given ones included).
    Returns ``min_ade``, ``min_fde`` (metres) and ``num_agents``."""
    future_valid = future_valid.bool()
    distance = torch.linalg.vector_norm(prediction.float() - target[:, None].float(), dim=-1)  # [B, K, N, Tf]
    distance = distance.masked_fill(~future_valid[:, None], 0.0)
    future_count = future_valid.sum(-1)  # [B, N]
    steps = (future_count + history_valid).clamp(min=1)  # [B, N]
    ade = distance.sum(-1) / steps[:, None]  # [B, K, N]
    _, fde, _, _ = displacement_errors(prediction, target, future_valid)  # [B, K, N]
    given = given.bool()
    min_ade = ade.amin(dim=1).masked_fill(given, 0.0)  # [B, N]
    min_fde = fde.amin(dim=1).masked_fill(given, 0.0)
    chosen = selection.bool() & (future_count > 0)
    count = int(chosen.sum())
    if count == 0:
        return {"min_ade": float("nan"), "min_fde": float("nan"), "num_agents": 0}
    return {"min_ade": float(min_ade[chosen].mean()), "min_fde": float(min_fde[chosen].mean()), "num_agents": count}


# ----------------------------------------------------------------------------- nuScenes keyframes

KEYFRAME_SECONDS = 0.5  # nuScenes annotates keyframes at 2 Hz
KEYFRAME_POINTS = 12  # the prediction challenge scores 6 s of future: 12 keyframes
CONVENTIONS = ("argoverse", "nuscenes", "nuscenes_keyframes")


def keyframe_steps(time_step: float, future_steps: int) -> torch.Tensor:
    """[12] indices into a future of ``future_steps`` steps of ``time_step`` s (step j is (j + 1) *
    time_step after "now") at the challenge's keyframes 0.5, 1.0, ..., 6.0 s after "now".

    On the 2 Hz grid of the nuScenes reader these are all 12 future steps; on the 10 Hz grid of
    ScenarioNet's nuScenes conversion (keyframes interpolated to 0.1 s) every fifth. A grid whose step
    does not divide 0.5 s, or whose future is shorter than 6 s, cannot be scored on keyframes."""
    stride = KEYFRAME_SECONDS / float(time_step)
    if not stride >= 1.0 - 1e-6 or abs(stride - round(stride)) > 1e-6:
        raise ValueError(f"the nuscenes_keyframes convention needs a time step that divides {KEYFRAME_SECONDS} s "
                         f"(2 Hz keyframes), got {time_step} s")
    steps = torch.arange(1, KEYFRAME_POINTS + 1) * int(round(stride)) - 1
    if int(steps[-1]) >= int(future_steps):
        raise ValueError(f"the nuscenes_keyframes convention scores {KEYFRAME_POINTS * KEYFRAME_SECONDS:g} s of future; "
                         f"this grid has {future_steps} future steps of {time_step} s")
    return steps


class KeyframeMetrics(MetricCollection):
    """The nuScenes metrics (``convention='nuscenes'``) on the challenge's 12 keyframes only: every
    ``update`` keeps the future steps ``steps`` (``keyframe_steps``) of the prediction, target and
    valid mask ([..., T, 2] / [..., T]) and passes them on; the rest is the collection's."""

    def __init__(self, metrics: dict[str, Metric], steps: torch.Tensor, **kwargs):
        super().__init__(metrics, **kwargs)
        self.keyframes = steps

    def update(self, prediction: torch.Tensor, probability: torch.Tensor | None, target: torch.Tensor,
               valid: torch.Tensor, agent_mask: torch.Tensor | None = None) -> None:
        steps = self.keyframes.to(prediction.device)
        super().update(prediction.index_select(-2, steps), probability, target.index_select(-2, steps),
                       valid.index_select(-1, steps), agent_mask)


def build_metrics(k: int, convention: str, joint: bool = False, miss_threshold: float = 2.0, prefix: str = "",
                  time_step: float | None = None, future_steps: int | None = None) -> MetricCollection:
    """``motion_metrics`` as one collection for ``convention`` (``CONVENTIONS``): ``nuscenes_keyframes``
    is the nuScenes set on the keyframes of a grid of ``time_step`` s and ``future_steps`` future steps.

    Without compute groups: every metric here has the same state layout (a total and a count), and
    torchmetrics merges metrics whose states are equal after the first update for good, so e.g.
    ``mr_1`` would go on reporting ``mr``'s value after a first batch in which every agent missed."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {list(CONVENTIONS)}, got {convention!r}")
    if convention == "nuscenes_keyframes":
        if time_step is None or future_steps is None:
            raise ValueError("the nuscenes_keyframes convention needs the grid's time step and future steps")
        metrics = motion_metrics(k, "nuscenes", joint, miss_threshold)
        return KeyframeMetrics(metrics, keyframe_steps(time_step, future_steps), prefix=prefix, compute_groups=False)
    return MetricCollection(motion_metrics(k, convention, joint, miss_threshold), prefix=prefix, compute_groups=False)
