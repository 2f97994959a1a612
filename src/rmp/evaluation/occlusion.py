"""Occlusion handling scored where the history is really missing: every observer view of a split, the
hard subsets of the occluded agents, and constant velocity from the same information as the model.

A split labelled from several observers (``rmp label-occlusion CACHE --observers V``) is V scored
views of each window: the same scene, another agent's line of sight, so other agents are occluded.
``evaluate_occlusion_views`` runs a checkpoint under the occlusion mask of each view, on the windows
where that view hides one of the agents the model is scored on, and scores these agent sets:

================  ====================================================================================
subset            the scored agents with a future and at least one shown history cell that ...
================  ====================================================================================
occluded          are occluded (ray-traced, from the view's observer) at one or more history steps
current_occluded  are occluded at the current step (the last history step)
hidden_5          are occluded somewhere and have at least 5 history cells hidden by the mask
few_shown         are occluded somewhere and have at most 2 shown history cells
================  ====================================================================================

(an agent with no shown cell does not exist for the model, ``rmp.masking``). The references, K = 1:

* ``shown_cells`` -- constant velocity from the shown cells only, the model's information: the last
  shown position moved on by the displacement per step between the last two shown cells (standing
  still with one shown cell); ``rmp.masking.anchor_positions``, the same rule as the anchors.
* ``stored_velocity`` -- the simulator's (or dataset's) velocity stored at the last shown cell, which
  the model never reads (it sees displacements between shown cells only): an upper reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from rmp.baselines import constant_velocity
from rmp.masking import anchor_positions
from rmp.evaluation.subsets import SubsetScores
from rmp.models.registry import is_joint
from rmp.occlusion.geometry import OCCLUDED

SUBSETS = ("occluded", "current_occluded", "hidden_5", "few_shown")
REFERENCES = ("shown_cells", "stored_velocity")
HIDDEN_STEPS = 5  # hidden_5: at least this many hidden history cells
FEW_SHOWN = 2  # few_shown: at most this many shown history cells


def subset_masks(out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The agent sets of ``SUBSETS`` ([B, N'] bool each) from a module's ``predict_step`` output under
    the occlusion mask (it needs ``occluded_in_history``, ``history_shown``, ``history_hidden`` and
    ``occluded_now``, which the module adds when the batch has visibility labels)."""
    for key in ("occluded_in_history", "history_shown", "history_hidden", "occluded_now"):
        if key not in out:
            raise ValueError(f"the predictions have no {key!r}: evaluate under the occlusion task with labelled data")
    base = out["agents"] & out["has_future"] & (out["history_shown"] >= 1)
    occluded = base & out["occluded_in_history"]
    return {
        "occluded": occluded,
        "current_occluded": base & out["occluded_now"],
        "hidden_5": occluded & (out["history_hidden"] >= HIDDEN_STEPS),
        "few_shown": occluded & (out["history_shown"] <= FEW_SHOWN),
    }


def shown_cell_velocity(masked: dict[str, torch.Tensor], future_steps: int) -> torch.Tensor:
    """Constant velocity from the shown cells of a masked batch (``Masker`` output): [B, 1, N, Tf, 2]
    in its scene frame. A function of the shown cells only."""
    h = int(masked["history_steps"][0])
    steps = torch.arange(h, h + future_steps, device=masked["shown"].device)
    anchor, _, _ = anchor_positions(masked["input_states"][..., :2], masked["shown"], steps)
    return anchor[:, None]


def stored_velocity(masked: dict[str, torch.Tensor], future_steps: int, time_step: float) -> torch.Tensor:
    """Constant velocity from the velocity stored at each agent's last shown history cell (not an
    input of the model): [B, 1, N, Tf, 2] in the masked batch's scene frame."""
    return constant_velocity({**masked, "agent_valid": masked["shown"]}, future_steps, time_step)


def windows_with_occlusion(dataset, batch_size: int = 256) -> list[int]:
    """Indices of the windows in which the dataset's labels (one view) occlude a scored agent at a
    history step: the only windows whose predictions the occlusion subsets read."""
    h = dataset.history_steps
    keep: list[int] = []
    for start in range(0, len(dataset), batch_size):
        indices = list(range(start, min(start + batch_size, len(dataset))))
        batch = dataset.__getitems__(indices)
        hidden = (batch["visibility"][:, :, :h] == OCCLUDED).any(dim=-1) & batch["scored"]
        keep += [indices[i] for i in torch.nonzero(hidden.any(dim=1)).flatten().tolist()]
    return keep


def evaluate_occlusion_views(checkpoint: str | Path, data_root: str | Path, split: str = "test", batch_size: int = 64,
                             observers: int | None = None, references: bool = True, full_history: bool = True) -> dict[str, Any]:
    """A task checkpoint under the occlusion mask of every observer view of ``DATA_ROOT/SPLIT``.

    Returns ``{"subsets": {SUBSET: {CONVENTION: metrics}}, "constant_velocity": {REFERENCE: {SUBSET:
    {CONVENTION: metrics}}}, "views": V, "windows": [windows scored per view], "scenarios": N}``, each
    metrics dict with ``num_agents``. ``observers``: the first so many views (default: every view
    the labels have). ``references=False`` leaves the constant-velocity figures out. ``full_history``:
    also ``"full_history": {SUBSET: {CONVENTION: metrics}}``, the same checkpoint under the motion mask
    (every history cell shown) on the same agents, which tells a model that breaks on gaps from one
    that is weak everywhere."""
    from rmp.data.loader import ScenarioDataset, make_loader
    from rmp.training.checkpoints import load_module

    module = load_module(checkpoint, {"mask": {"task": "occlusion"}})
    if module.config["stage"] == "pretrain":
        raise ValueError(f"{checkpoint}: a pretraining checkpoint; evaluate a finetune or scratch run")
    module.eval()
    config = module.config
    path = Path(data_root) / split
    first = ScenarioDataset(path, config["data"]["max_agents"], config["data"]["max_polylines"])
    views = int(first.cache.observers)
    if views < 1:
        raise ValueError(f"{path}: no occlusion labels; run `rmp label-occlusion {path} --observers V` first")
    if observers is not None:
        if not 1 <= observers <= views:
            raise ValueError(f"{path}: observers={observers}, but its labels hold {views} views")
        views = observers
    k, joint = int(config["model"]["num_modes"]), is_joint(config["model"]["name"])
    future, time_step = first.future_steps, first.time_step
    miss = float(config["eval"]["miss_threshold"])
    scores = SubsetScores(SUBSETS, k, joint, miss, REFERENCES if references else ())
    full_scores = SubsetScores(SUBSETS, k, joint, miss) if full_history else None
    datasets = [ScenarioDataset(path, config["data"]["max_agents"], config["data"]["max_polylines"], observer=view)
                for view in range(views)]
    chosen_per_view = [windows_with_occlusion(dataset) for dataset in datasets]
    with torch.no_grad():
        # the same checkpoint given every history cell (the motion mask) on the windows any view scores:
        # what the occlusion costs it on the same agents
        unmasked = _full_history_outputs(checkpoint, first, sorted(set().union(*chosen_per_view)), batch_size) if full_history else {}
        for view, (dataset, chosen) in enumerate(zip(datasets, chosen_per_view)):
            if not chosen:
                continue
            for index, batch in enumerate(make_loader(torch.utils.data.Subset(dataset, chosen), batch_size, shuffle=False)):
                out = module.predict_step(batch, index)
                if full_scores is not None:
                    rows = [unmasked[int(i)] for i in batch["index"]]
                    full_scores.update({key: torch.stack([row[key] for row in rows]) for key in rows[0]}, subset_masks(out))
                predictions = {}
                if references:
                    masked = module.masker(batch, epoch=0)  # the same (fixed) evaluation mask as predict_step
                    rows = out["truth"].shape[1]
                    predictions = {"shown_cells": shown_cell_velocity(masked, future)[:, :, :rows],
                                   "stored_velocity": stored_velocity(masked, future, time_step)[:, :, :rows]}
                scores.update(out, subset_masks(out), predictions)
    subsets, reference_figures = scores.compute()
    result: dict[str, Any] = {"subsets": subsets, "views": views, "windows": [len(c) for c in chosen_per_view],
                              "scenarios": len(first), "definitions": {"hidden_steps": HIDDEN_STEPS, "few_shown": FEW_SHOWN}}
    if full_scores is not None:
        result["full_history"] = full_scores.compute()[0]
    if references:
        result["constant_velocity"] = reference_figures
    return result


def _full_history_outputs(checkpoint: str | Path, dataset, indices: list[int], batch_size: int) -> dict[int, dict[str, torch.Tensor]]:
    """Per window (cache index) the checkpoint's prediction, probabilities, truth and valid under the
    motion mask, each in that pass's own scene frame (the metrics do not depend on the frame)."""
    from rmp.data.loader import make_loader
    from rmp.training.checkpoints import load_module

    module = load_module(checkpoint, {"mask": {"task": "motion"}}).eval()
    outputs: dict[int, dict[str, torch.Tensor]] = {}
    for index, batch in enumerate(make_loader(torch.utils.data.Subset(dataset, indices), batch_size, shuffle=False)):
        out = module.predict_step(batch, index)
        for row, window in enumerate(batch["index"].tolist()):
            outputs[window] = {key: out[key][row] for key in ("prediction", "probabilities", "truth", "valid")}
    return outputs
