"""The RMP paper's conditional figures (``--convention rmp_paper``): every step of every agent, the
given cells counted as exact, the given ego included; beside, never instead of, the honest ones."""

from __future__ import annotations

import json

import pytest
import torch

from rmp.cli import main
from rmp.metrics import paper_displacement

from tests.faults.helpers import tiny


def test_paper_figures_by_hand():
    # two agents, 4 valid history steps and 2 future steps each, two modes; agent 1 is the given ego
    target = torch.zeros(1, 2, 2, 2)
    prediction = torch.zeros(1, 2, 2, 2, 2)
    prediction[0, 0, 0, :, 0] = torch.tensor([3.0, 6.0])  # mode 0, agent 0: errors 3 and 6
    prediction[0, 1, 0, :, 0] = torch.tensor([1.0, 8.0])  # mode 1: errors 1 and 8
    prediction[0, :, 1, :, 0] = 5.0  # the ego's predictions do not count: its future is given
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    history = torch.tensor([[4, 4]])
    given = torch.tensor([[False, True]])
    values = paper_displacement(prediction, target, valid, history, given, torch.ones(1, 2, dtype=torch.bool))
    # agent 0: ADE over all 6 steps = (3 + 6) / 6 = 1.5 (mode 0) or (1 + 8) / 6 = 1.5; FDE min(6, 8) = 6; the ego 0
    assert values == {"min_ade": pytest.approx((1.5 + 0.0) / 2), "min_fde": pytest.approx((6.0 + 0.0) / 2), "num_agents": 2}
    # the future-only ADE of agent 0 would be 4.5: the paper's definition divides by every step
    alone = paper_displacement(prediction, target, valid, torch.zeros(1, 2, dtype=torch.long), given, torch.tensor([[True, False]]))
    assert alone["min_ade"] == pytest.approx(4.5) and alone["num_agents"] == 1


def test_rmp_paper_convention_from_the_command_line(synthetic_root, tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--config", "sumo/autobot_joint/conditional.yaml",
                 *tiny(synthetic_root, run, "trainer.max_steps=2", "trainer.max_epochs=-1")]) == 0
    checkpoint = run / "checkpoints" / "last.ckpt"
    figures = {}
    for convention in ("nuscenes", "rmp_paper"):
        out = tmp_path / f"{convention}.json"
        assert main(["evaluate", str(checkpoint), "--data", str(synthetic_root), "--split", "test", "--task", "conditional",
                     "--convention", convention, "--out", str(out)]) == 0
        figures[convention] = json.loads(out.read_text())
    paper, honest = figures["rmp_paper"], figures["nuscenes"]
    assert paper["convention"] == "rmp_paper" and "not a benchmark" in paper["note"]
    # every agent with a future, the given ego included, against the honest set that leaves the ego out
    assert paper["metrics"]["num_agents"] > honest["metrics"]["num_agents"]
    assert paper["metrics"]["min_ade"] < honest["metrics"]["min_ade"]
