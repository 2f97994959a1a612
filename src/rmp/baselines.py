"""Reference predictors that need no training, to put learned numbers in context."""

from __future__ import annotations

import torch

from rmp.data.loader import ScenarioDataset, make_loader
from rmp.metrics import agent_set
from rmp.scenario import VX, VY, X, Y


def constant_velocity(batch: dict[str, torch.Tensor], future_steps: int, time_step: float) -> torch.Tensor:
    """Each agent keeps its last observed velocity: [B, 1, N, Tf, 2] in the scene frame.

    Agents with no valid history step get their (zero) padding state, and are never scored.
    """
    h = int(batch["history_steps"][0])
    valid = batch["agent_valid"][:, :, :h]  # [B, N, H]
    steps = torch.arange(h, device=valid.device)
    last = torch.where(valid, steps, -1).amax(dim=-1).clamp(min=0)  # [B, N]
    state = torch.gather(batch["agent_states"], 2, last[:, :, None, None].expand(-1, -1, 1, batch["agent_states"].shape[-1]))[:, :, 0]
    position, velocity = state[..., [X, Y]], state[..., [VX, VY]]  # [B, N, 2]
    # the future starts at step h; an agent last seen at step s has (h - 1 - s) steps to catch up
    ahead = (torch.arange(1, future_steps + 1, device=valid.device)[None, None] + (h - 1 - last)[..., None]) * time_step  # [B, N, Tf]
    return (position[:, :, None] + velocity[:, :, None] * ahead[..., None])[:, None]


def evaluate_constant_velocity(dataset: ScenarioDataset, metrics, agents: str = "scored", batch_size: int = 128) -> dict[str, float]:
    """Score constant velocity with ``metrics`` (a MetricCollection built for K = 1)."""
    h, f = dataset.history_steps, dataset.future_steps
    count = 0
    for batch in make_loader(dataset, batch_size, shuffle=False):
        prediction = constant_velocity(batch, f, dataset.time_step)
        truth, valid = batch["agent_states"][:, :, h:, :2], batch["agent_valid"][:, :, h:]
        has_future = valid.any(dim=-1) & batch["agent_valid"][:, :, :h].any(dim=-1)
        selection = agent_set(agents, batch["scored"], has_future)
        metrics.update(prediction, None, truth, valid, selection)
        count += int(selection.sum())
    values: dict[str, float] = {name: float(value) for name, value in metrics.compute().items()}
    values["num_agents"] = count
    return values
