"""Nothing hidden or future reaches a model.

The rule (README, ``rmp.masking``): the inputs, the scene frame, the anchor of the predictions and the
set of agents attended to are functions of the shown cells only. This test enforces it for every
registered backbone, every task mask and every pretraining profile: scramble every cell that is not
shown (positions, headings, velocities, sizes; the validity of hidden cells, so agents that exist
only in the future appear and vanish; the type of agents with no shown cell) and the outputs of the
masked batch must not change.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rmp.data.synthetic import random_scenario
from rmp.masking import MaskConfig, Masker
from rmp.models import create_model, list_models
from rmp.models.registry import is_joint
from rmp.scenario import Visibility, normalize

HISTORY, FUTURE = 6, 8
TINY = {
    "autobot": dict(hidden_dim=32, num_encoder_blocks=1, num_decoder_blocks=1, num_heads=4, feedforward_dim=64, dropout=0.0),
    "hivt": dict(embed_dim=32, num_heads=4, num_temporal_layers=1, num_global_layers=1, dropout=0.0),
}
CASES = [
    ("motion", "pointwise"),
    ("conditional", "pointwise"),
    ("occlusion", "pointwise"),
    ("pretrain", "pointwise"),
    ("pretrain", "patchwise"),
    ("pretrain", "time"),
    ("pretrain", "suffix"),
    ("pretrain", "long_patch"),
]


def tiny_model(name: str) -> torch.nn.Module:
    family = next((key for key in TINY if name.startswith(key)), None)
    torch.manual_seed(0)
    model = create_model(name, **(TINY[family] if family else {}))
    return model.eval()


def loader_batch(seed: int = 0, batch_size: int = 3, num_agents: int = 6) -> dict[str, torch.Tensor]:
    """A batch in the loader's format (``rmp.data.loader``), with random visibility labels."""
    scenarios = [
        normalize(random_scenario(seed + i, num_agents, HISTORY, FUTURE, num_polylines=5, points=4)) for i in range(batch_size)
    ]
    valid = torch.from_numpy(np.stack([s.valid for s in scenarios]))
    valid[0, 3, :HISTORY] = False  # an agent that exists only in the future
    generator = torch.Generator().manual_seed(seed)
    labels = torch.tensor([int(Visibility.OCCLUDED), int(Visibility.VISIBLE), int(Visibility.OUT_OF_VIEW)], dtype=torch.int8)
    visibility = labels[torch.randint(0, 3, valid.shape, generator=generator)]
    visibility[:, 0, HISTORY - 2 :] = int(Visibility.VISIBLE)  # the focal is seen at the end of its history
    visibility[1, 2] = int(Visibility.OCCLUDED)  # an agent hidden for its whole history
    ego = torch.ones(batch_size, dtype=torch.int64)
    ego[2] = 0  # one sample whose ego is the focal agent
    return {
        "agent_states": torch.from_numpy(np.stack([s.states for s in scenarios])),
        "agent_valid": valid,
        "agent_type": torch.from_numpy(np.stack([s.agent_type for s in scenarios])).long(),
        "agent_mask": valid.any(-1),
        "scored": torch.ones(batch_size, num_agents, dtype=torch.bool),
        "focal_index": torch.zeros(batch_size, dtype=torch.int64),
        "ego_index": ego,
        "map_points": torch.from_numpy(np.stack([s.map_points for s in scenarios])),
        "map_valid": torch.from_numpy(np.stack([s.map_valid for s in scenarios])),
        "map_type": torch.from_numpy(np.stack([s.map_type for s in scenarios])).long(),
        "frame": torch.zeros(batch_size, 3, dtype=torch.float64),
        "index": torch.arange(batch_size, dtype=torch.int64) + 10 * seed,
        "history_steps": torch.full((batch_size,), HISTORY, dtype=torch.int64),
        "visibility": visibility,
    }


def scramble_unshown(batch: dict[str, torch.Tensor], masker: Masker, seed: int) -> dict[str, torch.Tensor]:
    """Change everything the mask does not show, keeping every shown cell as it is."""
    generator = torch.Generator().manual_seed(1000 + seed)
    shown = masker.shown_mask(batch) & batch["agent_valid"]  # [B, N, T]
    mask = masker.shown_mask(batch)  # before validity: where validity may change freely
    out = dict(batch)
    noise = torch.randn(batch["agent_states"].shape, generator=generator) * 500.0
    out["agent_states"] = torch.where(shown[..., None], batch["agent_states"], noise)
    flip = torch.rand(shown.shape, generator=generator) < 0.5
    out["agent_valid"] = torch.where(mask, batch["agent_valid"], flip)
    out["agent_mask"] = out["agent_valid"].any(-1)
    unseen_agent = ~shown.any(-1)  # the type of an agent with no shown cell is not the model's to know
    out["agent_type"] = torch.where(unseen_agent, torch.randint(0, 4, batch["agent_type"].shape, generator=generator), batch["agent_type"])
    return out


def _outputs(model, masked, steps, agents):
    with torch.no_grad():
        return model(masked, steps=steps, agents=agents)


@pytest.mark.parametrize("name", list_models())
@pytest.mark.parametrize("task,profile", CASES)
def test_unshown_cells_do_not_change_the_outputs(name: str, task: str, profile: str) -> None:
    check_unshown_cells_do_not_change_the_outputs(tiny_model(name), name, task, profile)


def off_anchor(model: torch.nn.Module) -> torch.nn.Module:
    """Give the layers that start at zero (the output layers: an untrained model predicts its
    anchors) random weights, so the outputs depend on the network's features, which the test then
    checks too, not only on the anchors."""
    generator = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.ndim >= 2 and not parameter.any():
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.1)
    return model


def check_unshown_cells_do_not_change_the_outputs(model: torch.nn.Module, name: str, task: str, profile: str) -> None:
    """Outputs for the agents the model knows (``agent_mask``: some shown cell) and the mode logits
    are the same when every cell it is not shown changes; rows of agents it does not know are
    padding to it (never scored), whatever they hold."""
    off_anchor(model)
    masker = Masker(MaskConfig(task=task, profile=profile, ratio=0.6, patch_seconds=(0.2, 0.4)), seed=3, time_step=0.1)
    pretraining = task == "pretrain"
    steps = None if pretraining else torch.arange(HISTORY, HISTORY + FUTURE)
    agents = "all" if pretraining else None
    for seed in range(2):
        batch = loader_batch(seed)
        reference = masker(batch)
        scrambled = masker(scramble_unshown(batch, masker, seed))
        assert torch.equal(reference["shown"], scrambled["shown"])
        assert torch.equal(reference["agent_mask"], scrambled["agent_mask"]), "the agent set depends on hidden cells"
        assert torch.allclose(reference["frame"], scrambled["frame"]), "the scene frame depends on hidden cells"
        assert torch.equal(reference["input_states"], scrambled["input_states"])
        first, second = _outputs(model, reference, steps, agents), _outputs(model, scrambled, steps, agents)
        decoded = first["loc"].shape[2]
        known = reference["agent_mask"][:, :decoded]  # [B, N'] (AutoBot-Ego's focal row, or every row)
        for key in ("loc", "scale"):
            one, two = first[key].transpose(1, 2)[known], second[key].transpose(1, 2)[known]  # [agents, K, T', ...]
            assert one.numel() and torch.allclose(one, two, atol=1e-5), f"{name} {task}/{profile}: {key} changed"
        one, two = first["mode_logits"], second["mode_logits"]  # [B, K] scene-level, or per agent [B, N', K]
        if one.ndim == 3:  # per-agent modes: the rows of known agents (the others are padding)
            one, two = one[known], two[known]
        assert torch.allclose(one, two, atol=1e-5), f"{name} {task}/{profile}: mode_logits changed"


def test_scene_frame_moves_to_a_shown_cell() -> None:
    """Occlusion: the focal's last history cell is hidden, so the frame sits on its last shown one."""
    batch = loader_batch(0)
    batch["visibility"][:, 0, HISTORY - 1] = int(Visibility.OCCLUDED)
    batch["visibility"][:, 0, HISTORY - 2] = int(Visibility.VISIBLE)
    masked = Masker(MaskConfig(task="occlusion"))(batch)
    focal = masked["agent_states"][:, 0, HISTORY - 2]
    assert torch.allclose(focal[:, :2], torch.zeros(3, 2), atol=1e-5)
    assert torch.allclose(focal[:, 2], torch.zeros(3), atol=1e-5)


def test_conditional_task_never_scores_a_given_future() -> None:
    batch = loader_batch(0)  # sample 2: ego = focal
    masked = Masker(MaskConfig(task="conditional"))(batch)
    assert masked["task_sample"].tolist() == [True, True, False]
    assert not masked["target_mask"][2].any()
    assert masked["shown"][0, 1, HISTORY:].equal(masked["agent_valid"][0, 1, HISTORY:])  # the ego's plan is shown


def test_agents_seen_only_in_the_future_do_not_exist_for_the_model() -> None:
    batch = loader_batch(0)
    masked = Masker(MaskConfig(task="motion"))(batch)
    assert batch["agent_mask"][0, 3] and not masked["agent_mask"][0, 3]
    assert not masked["target_mask"][0, 3].any()


HIDDEN_KEYS = dict(TINY["autobot"], num_encoder_blocks=2, hidden_keys=True)
# AutoBot options that change what the network reads or how it places its outputs
OPTIONS = {"hidden_keys": HIDDEN_KEYS, "agent_frame_outputs": dict(TINY["autobot"], agent_frame_outputs=True),
           "agent_frame_inputs": dict(TINY["autobot"], agent_frame_inputs=True),
           "score_head": dict(TINY["autobot"], score_head=True),
           "unanchored": dict(TINY["autobot"], anchor=False),
           "plan_queries": dict(TINY["autobot"], plan_queries=True)}


@pytest.mark.parametrize("option", sorted(OPTIONS))
@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
@pytest.mark.parametrize("task,profile", CASES)
def test_autobot_options_still_leak_nothing(option: str, name: str, task: str, profile: str) -> None:
    # model.hidden_keys: after the first encoder block the hidden cells are keys too, so they must hold
    # only what the shown cells told them; model.agent_frame_outputs: the frame of each output comes
    # from a shown cell's heading
    torch.manual_seed(0)
    check_unshown_cells_do_not_change_the_outputs(create_model(name, **OPTIONS[option]).eval(), name, task, profile)


def test_hidden_keys_change_only_what_reads_hidden_cells() -> None:
    # the same weights with and without model.hidden_keys: identical where no encoded cell is hidden
    # (motion prediction on fully observed histories: the future steps are not encoded at all), and
    # different in conditional prediction, where the agents' hidden future cells read the ego's given
    # future at their own step and now pass it on
    torch.manual_seed(0)
    plain = create_model("autobot_ego", **dict(HIDDEN_KEYS, hidden_keys=False)).eval()
    torch.nn.init.normal_(plain.decoder.output[-1].weight, std=0.1)  # a model that has moved off its anchors
    keyed = create_model("autobot_ego", **HIDDEN_KEYS).eval()
    keyed.load_state_dict(plain.state_dict())
    batch = loader_batch(0)
    batch["agent_valid"][:, :, :HISTORY] = batch["agent_mask"][:, :, None]  # every real agent seen throughout its history
    batch["ego_index"][:] = 1
    steps = torch.arange(HISTORY, HISTORY + FUTURE)
    for task, same in (("motion", True), ("conditional", False)):
        masked = Masker(MaskConfig(task=task, hide_out_of_view=False), seed=3, time_step=0.1)(batch)
        first, second = _outputs(plain, masked, steps, None), _outputs(keyed, masked, steps, None)
        assert torch.allclose(first["loc"], second["loc"], atol=1e-6) == same, task


@pytest.mark.parametrize("name", [name for name in list_models() if not is_joint(name)])
def test_scene_modes_of_a_marginal_model_leak_nothing(name: str) -> None:
    """``rmp evaluate / predict --scene-modes``: the scene hypotheses built from a marginal model's
    modes (``rmp.scene_modes``) for the agents known before the future (scored among the agents the
    model sees) are the same when every unshown cell changes."""
    from rmp.scene_modes import combine_marginals

    model = off_anchor(tiny_model(name))
    masker = Masker(MaskConfig(task="motion", ratio=0.6), seed=3, time_step=0.1)
    steps = torch.arange(HISTORY, HISTORY + FUTURE)
    batch = loader_batch(0)
    combined = []
    for masked in (masker(batch), masker(scramble_unshown(batch, masker, 0))):
        output = _outputs(model, masked, steps, "all")
        candidates = masked["scored"] & masked["agent_mask"]
        combined.append(combine_marginals(output["loc"], output["mode_logits"].softmax(-1), candidates,
                                          generator=torch.Generator().manual_seed(0)))
        known = candidates
    first, second = combined
    assert torch.equal(first["combination"].masked_select(known[:, None]), second["combination"].masked_select(known[:, None]))
    assert torch.allclose(first["probabilities"], second["probabilities"])
    one, two = first["loc"].transpose(1, 2)[known], second["loc"].transpose(1, 2)[known]
    assert one.numel() and torch.allclose(one, two, atol=1e-5)
