"""AutoBot-Joint / AutoBot-Ego: output contract, masking safety, dropped hidden steps, decoded steps,
parameter layout, a tiny overfit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rmp.data.synthetic import random_scenario
from rmp.losses import AutoBotLoss
from rmp.masking import apply_mask, motion_mask
from rmp.models import AutoBot, create_model, list_models
from rmp.models.layers import SelfAttention, attention
from rmp.scenario import HEADING, normalize

TINY = dict(hidden_dim=32, num_encoder_blocks=1, num_decoder_blocks=1, num_heads=4, feedforward_dim=64, dropout=0.0)


def make_batch(
    batch_size: int = 2,
    num_agents: int = 4,
    history_steps: int = 5,
    future_steps: int = 6,
    num_polylines: int = 5,
    points: int = 4,
    seed: int = 0,
    shown_fraction: float = 0.6,
) -> dict[str, torch.Tensor]:
    """A batch in the loader's format plus a random ``shown`` mask and the ``input_states`` it leaves."""
    scenarios = [
        normalize(random_scenario(seed + i, num_agents, history_steps, future_steps, num_polylines=num_polylines, points=points))
        for i in range(batch_size)
    ]
    states = torch.from_numpy(np.stack([s.states for s in scenarios]))
    valid = torch.from_numpy(np.stack([s.valid for s in scenarios]))
    generator = torch.Generator().manual_seed(seed)
    shown = valid & (torch.rand(valid.shape, generator=generator) < shown_fraction)
    shown[:, 0, history_steps - 1] = valid[:, 0, history_steps - 1]
    return {
        "agent_states": states,
        "agent_valid": valid,
        "agent_mask": valid.any(-1),
        "agent_type": torch.from_numpy(np.stack([s.agent_type for s in scenarios])).long(),
        "map_points": torch.from_numpy(np.stack([s.map_points for s in scenarios])),
        "map_valid": torch.from_numpy(np.stack([s.map_valid for s in scenarios])),
        "map_type": torch.from_numpy(np.stack([s.map_type for s in scenarios])).long(),
        "shown": shown,
        "input_states": states * shown[..., None],
    }


def _assert_contract(output: dict[str, torch.Tensor], batch: int, modes: int, agents: int, steps: int) -> None:
    assert output["loc"].shape == (batch, modes, agents, steps, 2)
    assert output["scale"].shape == (batch, modes, agents, steps, 2)
    assert output["rho"].shape == (batch, modes, agents, steps)
    assert output["mode_logits"].shape == (batch, modes)
    for value in output.values():
        assert torch.isfinite(value).all()
    assert (output["scale"] > 0).all()
    assert (output["rho"].abs() < 1).all()


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
@pytest.mark.parametrize("num_agents,num_modes,history_steps,future_steps", [(1, 1, 3, 4), (3, 2, 5, 7), (5, 6, 2, 1)])
def test_output_shapes(name: str, num_agents: int, num_modes: int, history_steps: int, future_steps: int) -> None:
    model = create_model(name, num_modes=num_modes, **TINY)
    batch = make_batch(2, num_agents, history_steps, future_steps, seed=num_agents)
    output = model(batch)
    decoded = num_agents if name == "autobot_joint" else 1
    _assert_contract(output, 2, num_modes, decoded, history_steps + future_steps)


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_unshown_padded_agents_and_empty_map_are_finite(name: str) -> None:
    model = create_model(name, num_modes=3, **TINY)
    batch = make_batch(3, 4, 4, 4)
    batch["shown"][0, 1] = False  # a real agent never shown (no valid history either)
    batch["shown"][1] = False  # a scene where nothing is shown
    for key in ("agent_mask", "agent_valid", "shown"):
        batch[key][2, 3] = False  # a padding row
    batch["agent_type"][2, 3] = -1
    batch["map_valid"][2] = False  # no map at all
    batch["map_type"][2] = -1
    batch["input_states"] = batch["agent_states"] * batch["shown"][..., None]
    output = model(batch)
    _assert_contract(output, 3, 3, 4 if name == "autobot_joint" else 1, 8)
    sum(value.sum() for value in output.values()).backward()
    for parameter in model.parameters():
        assert parameter.grad is None or torch.isfinite(parameter.grad).all()


def test_hidden_cells_do_not_leak() -> None:
    model = create_model("autobot_joint", num_modes=2, **TINY).eval()
    batch = make_batch(2, 3, 4, 4)
    reference = model(batch)
    changed = dict(batch)
    noise = torch.randn_like(batch["agent_states"]) * 50
    changed["input_states"] = torch.where(batch["shown"][..., None], batch["input_states"], noise)
    output = model(changed)
    for key in reference:
        torch.testing.assert_close(output[key], reference[key])


def test_padding_rows_do_not_change_real_agents() -> None:
    model = create_model("autobot_joint", num_modes=2, **TINY).eval()
    batch = make_batch(2, 3, 4, 4)
    padded = {}
    for key, value in batch.items():
        if value.ndim >= 2 and value.shape[1] == 3 and key.startswith(("agent", "input", "shown")):
            fill = -1 if key == "agent_type" else 0
            value = torch.cat([value, torch.full_like(value[:, :1], fill)], dim=1)
        padded[key] = value
    reference, output = model(batch), model(padded)
    torch.testing.assert_close(output["loc"][:, :, :3], reference["loc"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(output["mode_logits"], reference["mode_logits"], rtol=1e-4, atol=1e-4)


def test_packed_self_attention_matches_unpacked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(attention, "MATMUL_TRAINING", False)  # the flash kernel under autograd: packed
    torch.manual_seed(0)
    packed = SelfAttention(16, 4, pack_length=32)
    plain = SelfAttention(16, 4, pack_length=0)
    plain.load_state_dict(packed.state_dict())
    x = torch.randn(13, 5, 16)  # 13 sequences: not a multiple of the pack size
    keys = torch.rand(13, 5) > 0.5
    keys[0] = False  # no key at all: each query still sees itself
    calls = []
    monkeypatch.setattr(attention.SelfAttention, "_packed", lambda *a, _f=SelfAttention._packed, **k: calls.append(1) or _f(*a, **k))
    torch.testing.assert_close(packed(x, keys), plain(x, keys), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(packed(x), plain(x), rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(packed(x, keys), plain(x, keys), rtol=1e-5, atol=1e-5)
    assert len(calls) == 3  # each call of the packed module packed


def test_parameter_prefixes_and_registry() -> None:
    assert {"autobot_joint", "autobot_ego"} <= set(list_models())
    model = create_model("autobot_joint")
    assert isinstance(model, AutoBot) and model.joint
    assert model.encoder_prefixes == ("encoder.", "map_encoder.")
    names = [name for name, _ in model.named_parameters()]
    assert all(name.startswith(("encoder.", "map_encoder.", "decoder.")) for name in names)
    ego = create_model("autobot_ego")
    encoder_state = {k: v for k, v in model.state_dict().items() if k.startswith(model.encoder_prefixes)}
    missing, unexpected = ego.load_state_dict(encoder_state, strict=False)
    assert not unexpected and all(name.startswith("decoder.") for name in missing)
    with pytest.raises(KeyError, match="unknown model"):
        create_model("autobot_nope")


def test_bad_inputs_raise_clear_errors() -> None:
    model = create_model("autobot_joint", **TINY)
    batch = make_batch()
    with pytest.raises(KeyError, match="shown"):
        model({k: v for k, v in batch.items() if k != "shown"})
    with pytest.raises(ValueError, match="input_states"):
        model({**batch, "input_states": batch["input_states"][..., :5]})


def test_tiny_batch_overfits() -> None:
    torch.manual_seed(0)
    model = create_model("autobot_joint", num_modes=2, **TINY)
    batch = make_batch(2, 3, 4, 6, num_polylines=4, points=4, shown_fraction=0.5)
    target_mask = batch["agent_valid"] & ~batch["shown"]  # reconstruct what is hidden
    loss_fn = AutoBotLoss()
    steps = 300
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    losses = []
    for _ in range(steps):
        terms = loss_fn(model(batch), batch["agent_states"][..., :2], target_mask)
        optimizer.zero_grad()
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # the summed NLL has sharp spikes
        optimizer.step()
        schedule.step()
        losses.append(terms["total"].item())
    with torch.no_grad():
        output = model.eval()(batch)
    distance = torch.linalg.vector_norm(output["loc"] - batch["agent_states"][:, None, ..., :2], dim=-1)  # [B, K, N, T]
    ade = (distance * target_mask[:, None]).sum((2, 3)) / target_mask[:, None].sum((2, 3))  # [B, K]
    assert losses[-1] < losses[0] - 0.5 * abs(losses[0])
    assert ade.amin(dim=1).max() < 0.35, ade  # metres; the tracks span tens of metres


def _motion_batch(batch_size: int = 2, num_agents: int = 4, history_steps: int = 5, future_steps: int = 6, seed: int = 0) -> dict[str, torch.Tensor]:
    """A motion-prediction input: the valid history shown, every future cell hidden (``motion_mask``)."""
    batch = make_batch(batch_size, num_agents, history_steps, future_steps, seed=seed)
    mask = motion_mask(torch.full((batch_size,), history_steps), num_agents, history_steps + future_steps)
    batch["shown"], batch["input_states"] = apply_mask(batch["agent_states"], batch["agent_valid"], mask)
    return batch


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
@pytest.mark.parametrize("kind", ["motion", "motion+dropout", "time_gaps", "nothing_shown"])
def test_dropping_hidden_steps_is_exact(name: str, kind: str) -> None:
    torch.manual_seed(0)
    model = create_model(name, num_modes=3, **TINY).eval()
    assert model.drop_hidden_steps
    batch = _motion_batch(2, 4, 5, 6)
    if kind == "motion+dropout":  # history cells hidden too; step 1 hidden everywhere
        batch["shown"] = batch["shown"] & (torch.rand(batch["shown"].shape, generator=torch.Generator().manual_seed(1)) < 0.7)
        batch["shown"][:, :, 1] = False
    elif kind == "time_gaps":  # a pretraining input whose steps 0, 4 and 7 are hidden for all agents
        batch = make_batch(2, 4, 5, 6)
        batch["shown"][:, :, [0, 4, 7]] = False
    elif kind == "nothing_shown":
        batch["shown"] = torch.zeros_like(batch["shown"])
    batch["input_states"] = batch["agent_states"] * batch["shown"][..., None]
    shown = batch["shown"] & batch["agent_mask"][:, :, None]
    encoded = model.encoded_steps(shown)
    expected = shown.flatten(0, 1).any(0).nonzero().squeeze(1)
    torch.testing.assert_close(encoded, expected if expected.numel() else torch.zeros(1, dtype=torch.long))
    for steps in (None, torch.arange(5, 11)):
        dropped = model(batch, steps=steps)
        model.drop_hidden_steps = False
        reference = model(batch, steps=steps)
        model.drop_hidden_steps = True
        assert dropped.keys() == reference.keys()
        for key in reference:
            torch.testing.assert_close(dropped[key], reference[key], rtol=1e-5, atol=1e-5)


def test_no_hidden_step_keeps_every_step() -> None:
    model = create_model("autobot_joint", **TINY)
    shown = torch.ones(2, 3, 7, dtype=torch.bool)
    shown[0, :, 2] = False  # hidden in one sample only: still encoded
    assert model.encoded_steps(shown) is None
    model.drop_hidden_steps = False
    assert model.encoded_steps(torch.zeros(2, 3, 7, dtype=torch.bool)) is None


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_decoding_chosen_steps(name: str) -> None:
    torch.manual_seed(0)
    model = create_model(name, num_modes=2, **TINY).eval()
    batch = _motion_batch(2, 3, 4, 5)
    decoded = 3 if name == "autobot_joint" else 1
    every = model(batch)
    torch.testing.assert_close(every["steps"], torch.arange(9))
    _assert_contract(every, 2, 2, decoded, 9)
    explicit = model(batch, steps=torch.arange(9))
    for key in every:
        torch.testing.assert_close(explicit[key], every[key])

    future = torch.arange(4, 9)
    output = model(batch, steps=future)
    _assert_contract(output, 2, 2, decoded, 5)
    torch.testing.assert_close(output["steps"], future)
    torch.testing.assert_close(output["mode_logits"], every["mode_logits"])  # the scene encoding is shared
    # the decoder attends over the decoded steps only: a different computation from slicing, but
    # one that depends on the set of steps, not their order, and on the real step indices
    order = torch.tensor([3, 0, 4, 2, 1])
    shuffled = model(batch, steps=future[order])
    for key in ("loc", "scale", "rho"):
        torch.testing.assert_close(shuffled[key], output[key][..., order, :] if key != "rho" else output[key][..., order], rtol=1e-5, atol=1e-5)
    shifted = model(batch, steps=future - 1)
    assert not torch.allclose(shifted["loc"], output["loc"])


def test_decoding_steps_trains() -> None:
    torch.manual_seed(0)
    model = create_model("autobot_joint", num_modes=2, **TINY)
    batch = _motion_batch(2, 3, 4, 5)
    future = torch.arange(4, 9)
    output = model(batch, steps=future)
    target_mask = (batch["agent_valid"] & ~batch["shown"])[:, :, future]
    loss = AutoBotLoss()(output, batch["agent_states"][:, :, future, :2], target_mask)["total"]
    loss.backward()
    grads = [parameter.grad for parameter in model.parameters() if parameter.grad is not None]
    assert grads and all(torch.isfinite(grad).all() for grad in grads)


@pytest.mark.parametrize("steps", [torch.tensor([0, 9]), torch.tensor([-1, 2]), torch.tensor([0.5]), torch.zeros(0, dtype=torch.long), torch.zeros(2, 2, dtype=torch.long)])
def test_bad_steps_raise(steps: torch.Tensor) -> None:
    model = create_model("autobot_joint", **TINY)
    with pytest.raises(ValueError, match="steps"):
        model(make_batch(1, 2, 4, 5), steps=steps)


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_untrained_model_predicts_the_anchor(name: str) -> None:
    """Motion input: the anchor of every future step is the constant-velocity extrapolation of the
    last two shown cells, and an untrained network outputs exactly that in every mode."""
    torch.manual_seed(0)
    model = create_model(name, **TINY).eval()
    history, future = 5, 6
    batch = _motion_batch(history_steps=history, future_steps=future)
    batch["shown"][:, :, : history - 2] = False  # only the last two history cells: the velocity is theirs
    batch["input_states"] = batch["input_states"] * batch["shown"][..., None]
    steps = torch.arange(history, history + future)
    with torch.no_grad():
        output = model(batch, steps=steps)
    xy = batch["agent_states"][..., :2]
    velocity = xy[:, :, history - 1] - xy[:, :, history - 2]  # [B, N, 2] per step
    ahead = torch.arange(1, future + 1, dtype=torch.float32)
    expected = xy[:, :, history - 1, None] + velocity[:, :, None] * ahead[None, None, :, None]  # [B, N, Tf, 2]
    rows = slice(None) if name == "autobot_joint" else slice(0, 1)
    both = batch["shown"][:, rows, history - 2] & batch["shown"][:, rows, history - 1]
    for mode in range(output["loc"].shape[1]):
        torch.testing.assert_close(output["loc"][:, mode][both], expected[:, rows][both], atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_unanchored_head_predicts_zeros_before_training_and_learns_positions(name: str) -> None:
    """model.anchor=false, the published AutoBots head: scene-frame positions with no anchor, so an
    untrained network puts every mode at the origin whatever the history, and the same weights give
    the same outputs for any shift of the history (nothing is added to them)."""
    torch.manual_seed(0)
    model = create_model(name, **TINY, anchor=False).eval()
    batch = _motion_batch(history_steps=5, future_steps=6)
    steps = torch.arange(5, 11)
    with torch.no_grad():
        output = model(batch, steps=steps)
    assert torch.equal(output["loc"], torch.zeros_like(output["loc"]))
    torch.testing.assert_close(output["scale"], torch.full_like(output["scale"], 10.0 * np.log(2.0) + 0.01), rtol=1e-5, atol=1e-5)
    # trained a little, it predicts positions away from the origin: the head is not stuck at zero
    model.train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    truth = batch["agent_states"][:, :, 5:, :2]
    rows = slice(None) if name == "autobot_joint" else slice(0, 1)
    for _ in range(30):
        loc = model(batch, steps=steps)["loc"]
        loss = (loc - truth[:, None, rows]).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < truth[:, None, rows].abs().mean().item() * 0.7
    with pytest.raises(ValueError, match="anchor"):
        create_model(name, **TINY, anchor=False, agent_frame_outputs=True)


def test_plan_queries_give_each_step_the_egos_given_cell() -> None:
    """model.plan_queries: each decoded step's query carries the ego's given cell at that step relative
    to the agent's anchor, zero where the ego's cell is hidden; untrained, the option changes nothing."""
    from rmp.masking import anchor_positions, conditional_mask

    torch.manual_seed(0)
    history, future = 5, 6
    batch = make_batch(2, 4, history, future, seed=0)
    batch["agent_valid"][:] = True
    batch["ego_index"] = torch.tensor([1, 2])
    shown = conditional_mask(torch.full((2,), history), batch["ego_index"], 4, history + future)
    batch["shown"], batch["input_states"] = apply_mask(batch["agent_states"], batch["agent_valid"], shown)
    steps = torch.arange(history, history + future)
    plain = create_model("autobot_joint", **TINY).eval()
    planned = create_model("autobot_joint", **TINY, plan_queries=True).eval()
    planned.load_state_dict(plain.state_dict(), strict=False)
    with torch.no_grad():
        torch.testing.assert_close(planned(batch, steps=steps)["loc"], plain(batch, steps=steps)["loc"])
    positions = batch["input_states"][..., :2]
    anchor, _, _ = anchor_positions(positions, batch["shown"], steps)
    features = planned.plan_features(batch, positions, batch["shown"], steps, anchor)  # [B, N, T', 3]
    # sample 1, agent 0, the 4th future step: the ego (row 2) there, relative to agent 0's anchor, in 10 m units
    expected = (positions[1, 2, history + 3] - anchor[1, 0, 3]) / 10.0
    torch.testing.assert_close(features[1, 0, 3, :2], expected)
    assert bool((features[..., 2] == 1).all())
    # under motion prediction the ego's future is hidden: no plan, every feature zero
    motion = motion_mask(torch.full((2,), history), 4, history + future)
    batch["shown"], batch["input_states"] = apply_mask(batch["agent_states"], batch["agent_valid"], motion)
    positions = batch["input_states"][..., :2]
    anchor, _, _ = anchor_positions(positions, batch["shown"], steps)
    assert not planned.plan_features(batch, positions, batch["shown"], steps, anchor).any()


def test_rotate_gaussian_is_the_covariance_turned() -> None:
    from rmp.models.autobot import rotate_gaussian

    generator = torch.Generator().manual_seed(0)
    offset, scale = torch.randn(50, 2, generator=generator), torch.rand(50, 2, generator=generator) + 0.1
    rho, angle = torch.rand(50, generator=generator) * 1.8 - 0.9, torch.rand(50, generator=generator) * 6.3 - 3.15
    moved, new_scale, new_rho = rotate_gaussian(offset.double(), scale.double(), rho.double(), angle.double(), max_correlation=1.0)
    rotation = torch.stack([torch.stack([angle.cos(), -angle.sin()], -1), torch.stack([angle.sin(), angle.cos()], -1)], -2).double()
    torch.testing.assert_close(moved, (rotation @ offset.double()[..., None])[..., 0])
    sx, sy, r = scale[:, 0].double(), scale[:, 1].double(), rho.double()
    sigma = torch.stack([torch.stack([sx * sx, r * sx * sy], -1), torch.stack([r * sx * sy, sy * sy], -1)], -2)
    turned = rotation @ sigma @ rotation.transpose(-1, -2)
    torch.testing.assert_close(new_scale, torch.stack([turned[:, 0, 0], turned[:, 1, 1]], -1).sqrt())
    torch.testing.assert_close(new_rho, turned[:, 0, 1] / (turned[:, 0, 0] * turned[:, 1, 1]).sqrt())
    same = rotate_gaussian(offset, scale, rho, torch.zeros(50))
    torch.testing.assert_close(same[0], offset)
    torch.testing.assert_close(same[1], scale)
    torch.testing.assert_close(same[2], rho)
    narrow = rotate_gaussian(offset[:1], torch.tensor([[10.0, 0.01]]), torch.zeros(1), torch.tensor([0.785]), 0.95)
    assert narrow[2].abs().item() == pytest.approx(0.95)  # capped, where the turned spread would reach ~1


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_agent_frame_outputs_move_along_each_agents_own_heading(name: str) -> None:
    # a decoder whose only output is "one unit forward" (last layer: zero weights, bias (1, 0, ...))
    # moves each agent from its anchor along the scene's x axis, and with agent_frame_outputs along
    # the heading of the shown cell the anchor comes from (the last history cell here)
    from rmp.masking import anchor_positions

    torch.manual_seed(0)
    plain = create_model(name, **TINY).eval()
    with torch.no_grad():
        plain.decoder.output[-1].bias.zero_()
        plain.decoder.output[-1].bias[0] = 1.0
    turned = create_model(name, agent_frame_outputs=True, **TINY).eval()
    turned.load_state_dict(plain.state_dict())
    history, future = 5, 6
    batch = _motion_batch(history_steps=history, future_steps=future)
    steps = torch.arange(history, history + future)
    with torch.no_grad():
        scene_frame, agent_frame = plain(batch, steps=steps)["loc"], turned(batch, steps=steps)["loc"]  # [B, K, N', T', 2]
    shown = batch["shown"] & batch["agent_mask"][:, :, None]
    anchor, _, ahead = anchor_positions(batch["input_states"][..., :2], shown, steps)
    rows = slice(None) if name == "autobot_joint" else slice(0, 1)
    reach = ((ahead + 1.0) * 0.5)[:, None, rows]  # [B, 1, N', T'] metres (step_scale 0.5)
    seen = shown[:, rows, history - 1][:, None, :, None].expand_as(reach)  # agents whose last history cell is shown
    heading = batch["input_states"][:, rows, history - 1, HEADING][:, None, :, None]  # [B, 1, N', 1]
    forward_x = torch.stack([reach, torch.zeros_like(reach)], -1)
    forward_heading = torch.stack([reach * heading.cos(), reach * heading.sin()], -1)
    assert seen.any()
    torch.testing.assert_close((scene_frame - anchor[:, None, rows])[seen.expand(-1, scene_frame.shape[1], -1, -1)],
                               forward_x.expand_as(scene_frame)[seen.expand(-1, scene_frame.shape[1], -1, -1)], atol=1e-5, rtol=0)
    torch.testing.assert_close((agent_frame - anchor[:, None, rows])[seen.expand(-1, scene_frame.shape[1], -1, -1)],
                               forward_heading.expand_as(scene_frame)[seen.expand(-1, scene_frame.shape[1], -1, -1)], atol=1e-5, rtol=0)


def test_agent_frame_inputs_read_motion_along_and_across_the_heading() -> None:
    from rmp.models.autobot import AgentEncoder
    from rmp.scenario import NUM_FEATURES

    encoder = AgentEncoder(hidden_dim=8, num_blocks=1, num_heads=2, feedforward_dim=16, agent_frame_inputs=True)
    heading = torch.tensor([0.0, 0.5, 2.0, -2.5])
    states = torch.zeros(1, 4, 1, NUM_FEATURES)
    states[..., HEADING] = heading[None, :, None]
    forward = torch.stack([heading.cos(), heading.sin()], -1) * 2.0  # 2 units a step along each heading
    left = torch.stack([-heading.sin(), heading.cos()], -1) * 0.5  # and 0.5 to its left
    displacement = (forward + left)[None, :, None]  # [1, 4, 1, 2]
    shown = torch.ones(1, 4, 1, dtype=torch.bool)
    features = encoder.features(states, displacement, shown, shown)  # [1, 4, 1, 12]
    assert features.shape[-1] == 12
    torch.testing.assert_close(features[0, :, 0, 10:], torch.tensor([[2.0, 0.5]]).expand(4, 2))
    assert not features[0, :, 0, 4:6].allclose(features[0, :1, 0, 4:6].expand(4, 2))  # the scene-frame ones differ


def test_ego_decodes_chosen_rows_as_decoding_all() -> None:
    """AutoBot-Ego with a [B, R] tensor of rows (pretraining with pretrain.decode_rows): each chosen
    row's outputs are those of decoding every row; AutoBot-Joint refuses a subset."""
    torch.manual_seed(0)
    model = create_model("autobot_ego", **TINY).eval()
    batch = make_batch(batch_size=3, num_agents=5)
    rows = torch.tensor([[2, 0], [4, 1], [3, 3]])
    with torch.no_grad():
        every = model(batch, agents="all")
        chosen = model(batch, agents=rows)
    assert chosen["loc"].shape[2] == 2 and chosen["mode_logits"].shape == (3, 2, model.num_modes)
    for b in range(3):
        for r in range(2):
            row = int(rows[b, r])
            for key in ("loc", "scale", "rho"):
                torch.testing.assert_close(chosen[key][b, :, r], every[key][b, :, row], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(chosen["mode_logits"][b, r], every["mode_logits"][b, row], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="row subset is for AutoBot-Ego"):
        create_model("autobot_joint", **TINY)(batch, agents=rows)


@pytest.mark.parametrize("options", [{}, {"score_head": True}, {"agent_frame_outputs": True}])
def test_ego_decodes_every_real_row_packed_as_the_padded_rows(options: dict) -> None:
    """``agents="all"`` on a batch with padding rows decodes the real rows only (packed, one agent a
    scene): their outputs are those of decoding every row, padding included, and the padding rows
    are finite fillers (loc 0, scale 1); gradients reach the model through the packed rows."""
    torch.manual_seed(0)
    model = create_model("autobot_ego", **TINY, **options).eval()
    batch = make_batch(batch_size=3, num_agents=4)
    padded = {}
    for key, value in batch.items():  # a padding row at the end of every scene, as the loader pads
        if value.ndim >= 2 and value.shape[1] == 4 and key.startswith(("agent", "input", "shown")):
            value = torch.cat([value, torch.full_like(value[:, :1], -1 if key == "agent_type" else 0)], dim=1)
        padded[key] = value
    for key in ("agent_valid", "shown", "input_states"):  # and row 2 of scene 1 empty: a gap inside a scene
        padded[key][1, 2] = 0
    padded["agent_mask"] = padded["agent_valid"].any(-1)
    padded["agent_type"][1, 2] = -1
    real = padded["agent_mask"]
    assert not bool(real.all()) and int(real.sum()) == int(batch["agent_mask"].sum()) - 1
    with torch.no_grad():
        packed = model(padded, agents="all")
        dense = model(padded, agents=torch.arange(5).expand(3, 5))  # every row gathered: no packing
    assert set(packed) == set(dense)
    for key in ("loc", "scale", "rho"):
        assert packed[key].shape == dense[key].shape
        torch.testing.assert_close(packed[key].movedim(2, 1)[real], dense[key].movedim(2, 1)[real], atol=1e-5, rtol=1e-5)
    for key in [k for k in ("mode_logits", "prior_logits") if k in packed]:
        assert packed[key].shape == (3, 5, model.num_modes)
        torch.testing.assert_close(packed[key][real], dense[key][real], atol=1e-5, rtol=1e-5)
    assert (packed["loc"].movedim(2, 1)[~real] == 0).all() and (packed["scale"].movedim(2, 1)[~real] == 1).all()
    model.train()
    model(padded, agents="all")["loc"].sum().backward()
    grads = [param.grad for param in model.decoder.parameters() if param.grad is not None]
    assert grads and sum(float(grad.abs().sum()) for grad in grads) > 0


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_probability_queries_from_the_decoder(name: str) -> None:
    """probability_queries='decoder': the mode logits change with the decoded trajectories (the
    queries carry them), stay finite for padded agents, and a misspelt value is refused."""
    torch.manual_seed(0)
    model = create_model(name, probability_queries="decoder", **TINY).eval()
    batch = make_batch(batch_size=2, num_agents=4)
    with torch.no_grad():
        before = model(batch)["mode_logits"]
        model.decoder.step_mode_seeds.add_(torch.randn_like(model.decoder.step_mode_seeds))  # other decoded features
        after = model(batch)["mode_logits"]
    assert torch.isfinite(before).all() and not torch.allclose(before, after)
    seeds = create_model(name, **TINY).eval()
    with torch.no_grad():
        base = seeds(batch)["mode_logits"]
        seeds.decoder.step_mode_seeds.add_(torch.randn_like(seeds.decoder.step_mode_seeds))
        torch.testing.assert_close(seeds(batch)["mode_logits"], base)  # AutoBots' queries ignore the trajectories
    with pytest.raises(ValueError, match="probability_queries"):
        create_model(name, probability_queries="decoded", **TINY)


@pytest.mark.parametrize("name", ["autobot_joint", "autobot_ego"])
def test_score_head_reports_its_own_probabilities_and_leaves_the_trajectories(name: str) -> None:
    """score_head: the reported mode_logits are the ModeScorer's, the AutoBots prior comes back as
    prior_logits, the trajectories are those of the same weights without it, and the loss's score
    term trains the scorer alone (it reads detached features)."""
    torch.manual_seed(0)
    model = create_model(name, score_head=True, **TINY).train()
    plain = create_model(name, **TINY).train()
    missing, unexpected = plain.load_state_dict(model.state_dict(), strict=False)
    assert not missing and unexpected and all(key.startswith("decoder.scorer.") for key in unexpected)
    torch.nn.init.normal_(model.decoder.output[-1].weight, std=0.1)  # off the anchors, so the modes differ
    plain.decoder.output[-1].weight.data.copy_(model.decoder.output[-1].weight)
    batch = make_batch(batch_size=2, num_agents=4)
    output, reference = model(batch), plain(batch)
    assert output["prior_logits"].shape == output["mode_logits"].shape == reference["mode_logits"].shape
    for key in ("loc", "scale", "rho"):
        torch.testing.assert_close(output[key], reference[key])
    torch.testing.assert_close(output["prior_logits"], reference["mode_logits"])
    assert not torch.allclose(output["mode_logits"], output["prior_logits"])
    target_mask = batch["agent_valid"] & ~batch["shown"]
    terms = AutoBotLoss()(output, batch["agent_states"][..., :2], target_mask)
    terms["score"].backward()
    for key, parameter in model.named_parameters():
        touched = parameter.grad is not None and bool(parameter.grad.abs().sum() > 0)
        if key.startswith("decoder.scorer."):
            continue
        assert not touched, key  # the score term reaches nothing but the scorer
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in model.decoder.scorer.parameters())
