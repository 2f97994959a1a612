"""HiVT: output contract, anchors, leak-free inputs, invariance to the scene frame, the local radius,
odd sizes, encoder transfer, parameter counts, a tiny overfit; and its loss (HiVTLoss)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rmp.data.synthetic import random_scenario
from rmp.losses import create_loss
from rmp.losses.laplace import HiVTLoss
from rmp.masking import anchor_positions
from rmp.models import create_model, list_models
from rmp.models.hivt import HiVT, agent_frames
from rmp.scenario import HEADING, VX, VY, X, Y, normalize

@pytest.fixture(autouse=True)
def one_thread():
    """These problems are tiny: one thread is several times faster than two (and the cores are shared)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TINY = dict(embed_dim=32, num_heads=4, num_temporal_layers=1, num_global_layers=1, dropout=0.0, num_modes=3, max_steps=32)


def make_batch(
    batch_size: int = 2,
    num_agents: int = 4,
    history_steps: int = 5,
    future_steps: int = 6,
    num_polylines: int = 6,
    points: int = 5,
    seed: int = 0,
    inputs: str = "pretrain",
) -> dict[str, torch.Tensor]:
    """Synthetic scenes in the loader's format; ``inputs``: ``"motion"`` shows the valid history,
    ``"pretrain"`` a random 60 % of the valid cells (history and future)."""
    scenarios = [
        normalize(random_scenario(seed + i, num_agents, history_steps, future_steps, num_polylines=num_polylines, points=points, extent=30.0))
        for i in range(batch_size)
    ]
    states = torch.from_numpy(np.stack([s.states for s in scenarios]))
    valid = torch.from_numpy(np.stack([s.valid for s in scenarios]))
    if inputs == "motion":
        shown = valid.clone()
        shown[:, :, history_steps:] = False
    else:
        shown = valid & (torch.rand(valid.shape, generator=torch.Generator().manual_seed(seed)) < 0.6)
    return {
        "agent_states": states,
        "agent_valid": valid,
        "agent_mask": shown.any(-1),
        "agent_type": torch.from_numpy(np.stack([s.agent_type for s in scenarios])).long(),
        "map_points": torch.from_numpy(np.stack([s.map_points for s in scenarios])),
        "map_valid": torch.from_numpy(np.stack([s.map_valid for s in scenarios])),
        "map_type": torch.from_numpy(np.stack([s.map_type for s in scenarios])).long(),
        "history_steps": torch.full((batch_size,), history_steps, dtype=torch.int64),
        "shown": shown,
        "input_states": torch.where(shown[..., None], states, torch.zeros(())),
    }


def tiny_model(seed: int = 0, **config) -> HiVT:
    """A small HiVT whose offsets are random (not the untrained zero), so the outputs carry the inputs."""
    torch.manual_seed(seed)
    model = HiVT(**{**TINY, **config})
    torch.nn.init.normal_(model.decoder.loc_readout.weight, std=0.3)
    return model


def _assert_contract(output: dict[str, torch.Tensor], batch: int, modes: int, agents: int, steps: int) -> None:
    assert output["loc"].shape == (batch, modes, agents, steps, 2)
    assert output["scale"].shape == (batch, modes, agents, steps, 2)
    assert output["mode_logits"].shape == (batch, agents, modes)
    assert output["steps"].shape == (steps,) and output["steps"].dtype == torch.int64
    assert output["anchor"].shape == (batch, agents, 2) and output["anchor_heading"].shape == (batch, agents)
    assert "rho" not in output
    for value in output.values():
        assert torch.isfinite(value.float()).all()
    assert (output["scale"] > 0).all()


def test_registry_attributes_and_parameter_counts() -> None:
    assert {"hivt64", "hivt128"} <= set(list_models())
    for name, expected in (("hivt64", 0.65e6), ("hivt128", 2.6e6)):
        model = create_model(name)
        assert isinstance(model, HiVT) and model.joint is False
        assert model.encoder_prefixes == ("local_encoder.", "global_interactor.")
        count = sum(p.numel() for p in model.parameters())
        assert abs(count - expected) <= 0.1 * expected, (name, count)
        names = [n for n, _ in model.named_parameters()]
        assert all(n.startswith(("local_encoder.", "global_interactor.", "decoder.")) for n in names)
    assert isinstance(create_loss("hivt", reg_weight=2.0), HiVTLoss)


@pytest.mark.parametrize("inputs", ["motion", "pretrain"])
def test_output_contract_and_decoded_steps(inputs: str) -> None:
    model = tiny_model().eval()
    batch = make_batch(2, 4, 5, 6, inputs=inputs)
    everything = model(batch)
    _assert_contract(everything, 2, 3, 4, 11)
    assert torch.equal(everything["steps"], torch.arange(11))
    future = model(batch, steps=torch.arange(5, 11))
    _assert_contract(future, 2, 3, 4, 6)
    # the readout of a step does not depend on which other steps are decoded
    torch.testing.assert_close(future["loc"], everything["loc"][:, :, :, 5:])
    torch.testing.assert_close(future["scale"], everything["scale"][:, :, :, 5:])
    torch.testing.assert_close(future["mode_logits"], everything["mode_logits"])


def test_untrained_model_predicts_the_anchor() -> None:
    batch = make_batch(2, 4, 5, 6, inputs="motion")
    has_frame = batch["shown"].any(-1)  # [B, N]
    anchor = batch["agent_states"][:, :, 4, :2]  # the last history step (every real agent has it here)
    shown_at_last = batch["shown"][:, :, 4]
    # anchor="last": every step at the frame origin, as the original HiVT
    output = HiVT(**TINY, anchor="last").eval()(batch)
    torch.testing.assert_close(output["anchor"][shown_at_last], anchor[shown_at_last])
    expected = output["anchor"][:, None, :, None].expand_as(output["loc"])
    assert torch.equal(output["loc"], expected)
    assert torch.equal(output["anchor"][~has_frame], torch.zeros_like(output["anchor"][~has_frame]))
    # the default: the constant-velocity anchor of each cell from shown cells (rmp.masking.anchor_positions)
    output = HiVT(**TINY).eval()(batch)
    extrapolated, _, _ = anchor_positions(batch["input_states"][..., :2], batch["shown"] & batch["agent_mask"][..., None], output["steps"])
    torch.testing.assert_close(output["loc"], extrapolated[:, None].expand_as(output["loc"]))


def test_anchor_rule() -> None:
    """The last shown cell at or before history_steps - 1, else the first shown cell after it."""
    states = torch.zeros(1, 3, 6, 7)
    states[..., X] = torch.arange(6.0)  # x = step index
    states[..., HEADING] = torch.arange(6.0) * 0.1
    shown = torch.zeros(1, 3, 6, dtype=torch.bool)
    shown[0, 0, [0, 1]] = True  # history ends early: anchor at step 1
    shown[0, 1, [4, 5]] = True  # no shown history: the nearest later cell, step 4
    shown[0, 2, [1, 2, 3, 5]] = True  # last history step shown (history_steps = 4)
    frames = agent_frames(states * shown[..., None], shown, torch.tensor([4]))
    torch.testing.assert_close(frames.origin[0, :, 0], torch.tensor([1.0, 4.0, 3.0]))
    torch.testing.assert_close(frames.heading[0], torch.tensor([0.1, 0.4, 0.3]))
    assert frames.valid.all()


@pytest.mark.parametrize("inputs", ["motion", "pretrain"])
def test_hidden_cells_do_not_leak(inputs: str) -> None:
    model = tiny_model().eval()
    batch = make_batch(2, 5, 5, 6, inputs=inputs)
    batch["shown"][0, 3] = False  # an agent with no shown cell at all...
    batch["agent_mask"][0, 3] = True  # ...that the loader still lists
    batch["input_states"] = torch.where(batch["shown"][..., None], batch["agent_states"], torch.zeros(()))
    reference = model(batch)
    generator = torch.Generator().manual_seed(1)
    noise = torch.randn(batch["input_states"].shape, generator=generator) * 1e3
    changed = dict(batch)
    changed["input_states"] = torch.where(batch["shown"][..., None], batch["input_states"], noise)
    changed["map_points"] = torch.where(batch["map_valid"][..., None], batch["map_points"], torch.randn(batch["map_points"].shape) * 1e3)
    output = model(changed)
    for key in reference:
        torch.testing.assert_close(output[key], reference[key], rtol=0, atol=0)


def test_agent_without_shown_cell_changes_no_other_agent() -> None:
    model = tiny_model().eval()
    batch = make_batch(2, 4, 5, 6, inputs="pretrain")
    extra = {}
    for key, value in batch.items():
        if key in ("agent_states", "agent_valid", "agent_mask", "agent_type", "shown", "input_states"):
            row = torch.ones_like(value[:, :1]) * 7 if key != "shown" else torch.zeros_like(value[:, :1])
            value = torch.cat([value, row.to(value.dtype)], dim=1)
        extra[key] = value
    reference, output = model(batch), model(extra)
    torch.testing.assert_close(output["loc"][:, :, :4], reference["loc"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(output["scale"][:, :, :4], reference["scale"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(output["mode_logits"][:, :4], reference["mode_logits"], rtol=1e-5, atol=1e-5)
    assert torch.isfinite(output["loc"][:, :, 4]).all()


def _transform_scene(batch: dict[str, torch.Tensor], angle: float, shift: tuple[float, float]) -> dict[str, torch.Tensor]:
    """Rotate the scene by ``angle`` about the origin, then translate by ``shift`` (positions,
    headings, velocities, map points); hidden cells stay zero."""
    cos, sin = math.cos(angle), math.sin(angle)
    rotation = torch.tensor([[cos, -sin], [sin, cos]], dtype=batch["input_states"].dtype)
    offset = torch.tensor(shift, dtype=rotation.dtype)
    states = batch["input_states"].clone()
    states[..., X : Y + 1] = states[..., X : Y + 1] @ rotation.T + offset
    states[..., VX : VY + 1] = states[..., VX : VY + 1] @ rotation.T
    states[..., HEADING] = states[..., HEADING] + angle
    moved = dict(batch)
    moved["input_states"] = torch.where(batch["shown"][..., None], states, torch.zeros((), dtype=states.dtype))
    moved["map_points"] = batch["map_points"] @ rotation.T + offset
    return moved


def _in_agent_frames(output: dict[str, torch.Tensor]) -> torch.Tensor:
    """``loc`` [B, K, N, T, 2] in each agent's own frame."""
    heading = output["anchor_heading"][:, None, :, None]
    cos, sin = torch.cos(heading), torch.sin(heading)
    relative = output["loc"] - output["anchor"][:, None, :, None]
    x, y = relative[..., 0], relative[..., 1]
    return torch.stack([cos * x + sin * y, cos * y - sin * x], dim=-1)


@pytest.mark.parametrize("inputs", ["motion", "pretrain"])
def test_rotating_and_translating_the_scene_changes_nothing_in_agent_frames(inputs: str) -> None:
    model = tiny_model().double().eval()
    batch = make_batch(2, 5, 5, 6, inputs=inputs)
    batch = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    reference = model(batch)
    local = _in_agent_frames(reference)
    assert local.abs().max() > 0.1  # the offsets are not trivially zero
    for angle, shift in ((0.7, (35.0, -12.0)), (-2.9, (-400.0, 250.0))):
        output = model(_transform_scene(batch, angle, shift))
        torch.testing.assert_close(_in_agent_frames(output), local, rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(output["scale"], reference["scale"], rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(output["mode_logits"], reference["mode_logits"], rtol=1e-7, atol=1e-7)


def _two_agent_batch(distance: float) -> dict[str, torch.Tensor]:
    """Agent 0 drives along +x from the origin; agent 1 drives along -x, ``distance`` metres to the
    side; one lane next to agent 0 and one next to agent 1."""
    steps, history = 8, 5
    states = torch.zeros(1, 2, steps, 7)
    t = torch.arange(steps, dtype=torch.float32)
    states[0, 0, :, X] = t
    states[0, 0, :, VX] = 10.0
    states[0, 1, :, X] = 5.0 - t
    states[0, 1, :, Y] = distance
    states[0, 1, :, HEADING] = math.pi
    states[0, 1, :, VX] = -10.0
    states[..., 5], states[..., 6] = 4.5, 1.8
    shown = torch.zeros(1, 2, steps, dtype=torch.bool)
    shown[:, :, :history] = True
    map_points = torch.zeros(1, 2, 3, 2)
    map_points[0, 0, :, 0] = torch.tensor([0.0, 5.0, 10.0])
    map_points[0, 1, :, 0] = torch.tensor([10.0, 5.0, 0.0])
    map_points[0, 1, :, 1] = distance + 2.0
    return {
        "agent_states": states,
        "input_states": states * shown[..., None],
        "shown": shown,
        "agent_mask": shown.any(-1),
        "agent_type": torch.zeros(1, 2, dtype=torch.int64),
        "map_points": map_points,
        "map_valid": torch.ones(1, 2, 3, dtype=torch.bool),
        "map_type": torch.zeros(1, 2, dtype=torch.int64),
        "history_steps": torch.tensor([history]),
    }


def _local_embeddings(model: HiVT, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    captured = {}
    handle = model.local_encoder.register_forward_hook(lambda module, args, out: captured.update(out=out))
    try:
        model(batch)
    finally:
        handle.remove()
    return captured["out"]  # [B, N, D]


def test_agents_and_lanes_beyond_the_radius_do_not_reach_the_local_encoder() -> None:
    model = tiny_model(local_radius=50.0).eval()
    far = _two_agent_batch(80.0)
    reference = _local_embeddings(model, far)
    # move agent 1 and its lane around (still beyond 50 m): agent 0's local embedding stays
    moved = _two_agent_batch(80.0)
    moved["input_states"][0, 1, :5, Y] += torch.linspace(0.0, 20.0, 5)
    moved["input_states"][0, 1, :5, HEADING] += 0.5
    moved["map_points"][0, 1, :, 1] += 15.0
    output = _local_embeddings(model, moved)
    torch.testing.assert_close(output[0, 0], reference[0, 0], rtol=0, atol=0)
    assert not torch.allclose(output[0, 1], reference[0, 1])
    # the global interactor does see beyond the radius
    assert not torch.allclose(model(moved)["loc"][0, :, 0], model(far)["loc"][0, :, 0])
    # within the radius, the neighbour and its lane do matter
    near, near_moved = _two_agent_batch(20.0), _two_agent_batch(20.0)
    near_moved["input_states"][0, 1, :5, Y] += 5.0
    assert not torch.allclose(_local_embeddings(model, near)[0, 0], _local_embeddings(model, near_moved)[0, 0])


def test_odd_sizes_are_finite() -> None:
    model = tiny_model()
    # one agent, no map at all (every point invalid), a single point per polyline
    one = make_batch(1, 1, 4, 3, num_polylines=3, points=4, inputs="motion")
    one["map_points"], one["map_valid"] = one["map_points"][:, :, :1], one["map_valid"][:, :, :1] & False
    one["map_type"][:] = -1
    _assert_contract(model(one), 1, 3, 1, 7)
    # an agent with no shown cell, a padding row, a scene where nothing is shown, no polyline
    batch = make_batch(3, 4, 4, 4)
    batch["map_points"], batch["map_valid"], batch["map_type"] = batch["map_points"][:, :0], batch["map_valid"][:, :0], batch["map_type"][:, :0]
    batch["shown"][0, 1] = False
    batch["shown"][1] = False
    for key in ("agent_mask", "shown"):
        batch[key][2, 3] = False
    batch["agent_type"][2, 3] = -1
    batch["agent_mask"] = batch["shown"].any(-1)
    batch["input_states"] = torch.where(batch["shown"][..., None], batch["agent_states"], torch.zeros(()))
    output = model(batch)
    _assert_contract(output, 3, 3, 4, 8)
    sum(value.float().sum() for value in output.values()).backward()
    for parameter in model.parameters():
        assert parameter.grad is None or torch.isfinite(parameter.grad).all()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _assert_contract(model(batch, steps=torch.arange(4, 8)), 3, 3, 4, 4)


def test_encoder_weights_transfer_by_prefix() -> None:
    pretrained = tiny_model(seed=1).eval()
    fresh = tiny_model(seed=2).eval()
    encoder = {k: v for k, v in pretrained.state_dict().items() if k.startswith(pretrained.encoder_prefixes)}
    assert encoder and any(k.startswith("global_interactor.") for k in encoder)
    missing, unexpected = fresh.load_state_dict(encoder, strict=False)
    assert not unexpected and missing and all(name.startswith("decoder.") for name in missing)
    batch = make_batch(2, 4, 5, 6, inputs="motion")
    torch.testing.assert_close(_local_embeddings(fresh, batch), _local_embeddings(pretrained, batch))
    assert not torch.equal(fresh.decoder.loc_readout.weight, pretrained.decoder.loc_readout.weight)


@pytest.mark.parametrize("anchor", ["last", "extrapolated"])
def test_tiny_batch_overfits(anchor: str) -> None:
    torch.manual_seed(0)
    model = HiVT(**{**TINY, "num_modes": 6}, anchor=anchor)
    batch = make_batch(2, 4, 5, 6, inputs="motion")
    steps = torch.arange(5, 11)
    target = batch["agent_states"][:, :, 5:, :2]
    target_mask = batch["agent_valid"][:, :, 5:] & batch["agent_mask"][:, :, None]
    loss_fn = HiVTLoss()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    # decayed to zero: at a constant 3e-3 the last steps oscillate, and where they end depended on
    # the float rounding (0.010 with 2 threads, 0.035 with 1 on the same AVX2 machine)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, 200)
    first = loss_fn(model(batch, steps=steps), target, target_mask)["ade"].item()
    for _ in range(200):
        terms = loss_fn(model(batch, steps=steps), target, target_mask)
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
        schedule.step()
    with torch.no_grad():
        final = loss_fn(model.eval()(batch, steps=steps), target, target_mask)["ade"].item()
    if anchor == "last":  # from the frame origin: metres to learn
        assert final < 0.1 * first and final < 0.3, (first, final)
    else:  # the constant-velocity anchor starts within centimetres of these constant-turn tracks
        assert final < 0.1 * first and final < 0.005, (first, final)


def test_bad_inputs_raise_clear_errors() -> None:
    model = tiny_model()
    batch = make_batch()
    with pytest.raises(KeyError, match="history_steps"):
        model({k: v for k, v in batch.items() if k != "history_steps"})
    with pytest.raises(ValueError, match="max_steps"):
        model(make_batch(1, 2, 20, 20))
    with pytest.raises(ValueError, match="steps must lie"):
        model(batch, steps=torch.tensor([0, 99]))


# ----------------------------------------------------------------------------- the loss


def _prediction(loc: torch.Tensor, scale: torch.Tensor, logits: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"loc": loc, "scale": scale, "mode_logits": logits}


def test_loss_scores_the_best_mode_with_the_laplace_nll() -> None:
    target = torch.zeros(1, 2, 3, 2)
    target_mask = torch.tensor([[[True, True, False], [False, False, False]]])  # agent 1 has no target
    loc = torch.zeros(1, 2, 2, 3, 2)
    loc[:, 0] = 3.0  # mode 0 is off by (3, 3)
    loc[:, 1, :, :, 0] = 1.0  # mode 1 is off by (1, 0): the best
    scale = torch.full_like(loc, 2.0)
    logits = torch.zeros(1, 2, 2, requires_grad=True)
    loc.requires_grad_(True)
    terms = HiVTLoss()(_prediction(loc, scale, logits), target, target_mask)
    # per cell: (log 4 + 1/2) + (log 4 + 0), averaged over 2 cells x 2 axes
    torch.testing.assert_close(terms["reg"], torch.tensor(math.log(4.0) + 0.25))
    soft = torch.softmax(-torch.tensor([3 * math.sqrt(2), 1.0]), 0)
    torch.testing.assert_close(terms["cls"], -(soft * torch.log_softmax(torch.zeros(2), 0)).sum())
    torch.testing.assert_close(terms["ade"], torch.tensor(1.0))
    torch.testing.assert_close(terms["total"], terms["reg"] + terms["cls"])
    terms["total"].backward()
    assert loc.grad[:, 0].abs().sum() == 0 and loc.grad[:, 1, :, :2].abs().sum() > 0  # winner takes all
    assert loc.grad[:, :, 1].abs().sum() == 0  # no target, no gradient
    per_agent = HiVTLoss(reduction="none")(_prediction(loc, scale, logits), target, target_mask)
    assert per_agent["reg"].shape == (1, 2) and per_agent["cls"][0, 1] == 0 and per_agent["reg"][0, 1] == 0


def test_loss_reads_scales_along_the_agents_axes() -> None:
    target = torch.zeros(1, 1, 1, 2)
    target_mask = torch.ones(1, 1, 1, dtype=torch.bool)
    loc = torch.tensor([0.0, 2.0]).view(1, 1, 1, 1, 2)  # off by 2 m along scene y
    scale = torch.tensor([1.0, 4.0]).view(1, 1, 1, 1, 2)  # sharp along the first axis
    logits = torch.zeros(1, 1, 1)
    scene = HiVTLoss()(_prediction(loc, scale, logits), target, target_mask)["reg"]
    facing_y = HiVTLoss()({**_prediction(loc, scale, logits), "anchor_heading": torch.tensor([[math.pi / 2]])}, target, target_mask)["reg"]
    torch.testing.assert_close(scene, torch.tensor((math.log(2) + math.log(8) + 0.5) / 2))
    torch.testing.assert_close(facing_y, torch.tensor((math.log(2) + 2.0 + math.log(8)) / 2))
