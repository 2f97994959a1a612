"""Metrics on several agent subsets at once, for a model and for reference predictors (K = 1), in
both minADE conventions: the accumulator the occlusion and conditional studies score with."""

from __future__ import annotations

from typing import Any, Sequence

import torch

from rmp.metrics import build_metrics

CONVENTIONS = ("argoverse", "nuscenes")


class SubsetScores:
    """``update`` with a module's ``predict_step`` output, a mask [B, N'] per subset and the
    predictions [B, 1, N', Tf, 2] of each reference; ``compute`` gives ``(subsets, references)``:
    ``{SUBSET: {CONVENTION: metrics}}`` and ``{REFERENCE: {SUBSET: {CONVENTION: metrics}}}``, each
    metrics dict with ``num_agents`` (an empty subset: ``{"num_agents": 0}`` only)."""

    def __init__(self, names: Sequence[str], k: int, joint: bool, miss_threshold: float, references: Sequence[str] = ()):
        self.names, self.references = tuple(names), tuple(references)

        def collections(modes: int) -> dict[str, Any]:
            return {name: {c: build_metrics(modes, c, joint, miss_threshold) for c in CONVENTIONS} for name in self.names}

        self.model = collections(k)
        self.reference = {ref: collections(1) for ref in self.references}
        self.counts = {name: 0 for name in self.names}

    def update(self, out: dict[str, torch.Tensor], masks: dict[str, torch.Tensor], references: dict[str, torch.Tensor] | None = None) -> None:
        references = references or {}
        for name in self.names:
            selection = masks[name]
            self.counts[name] += int(selection.sum())
            for convention in CONVENTIONS:
                self.model[name][convention].update(out["prediction"], out["probabilities"], out["truth"], out["valid"], selection)
                for ref, prediction in references.items():
                    self.reference[ref][name][convention].update(prediction, None, out["truth"], out["valid"], selection)

    def _values(self, collection, name: str) -> dict[str, float]:
        if self.counts[name] == 0:
            return {"num_agents": 0}
        values = {key: float(value) for key, value in collection.compute().items()}
        values["num_agents"] = self.counts[name]
        return values

    def compute(self) -> tuple[dict[str, Any], dict[str, Any]]:
        subsets = {name: {c: self._values(self.model[name][c], name) for c in CONVENTIONS} for name in self.names}
        references = {ref: {name: {c: self._values(self.reference[ref][name][c], name) for c in CONVENTIONS} for name in self.names}
                      for ref in self.references}
        return subsets, references
