"""The occlusion study's references and subsets (``rmp.evaluation.occlusion``): constant velocity
from the shown cells only, the hard subsets on a hand-built scene, every observer view scored."""

from __future__ import annotations

import torch

from rmp.evaluation.occlusion import SUBSETS, shown_cell_velocity, stored_velocity, subset_masks
from rmp.masking import MaskConfig, Masker
from rmp.scenario import VX, VY, Visibility

from tests.test_leakage import FUTURE, HISTORY, loader_batch, scramble_unshown

OCC, VIS = int(Visibility.OCCLUDED), int(Visibility.VISIBLE)


def test_constant_velocity_from_shown_cells_reads_nothing_else():
    masker = Masker(MaskConfig(task="occlusion"))
    batch = loader_batch(0)
    fair = shown_cell_velocity(masker(batch), FUTURE)
    for seed in range(3):
        scrambled = scramble_unshown(batch, masker, seed)
        # the stored velocities of shown cells too: the fair reference never reads a velocity channel
        states = scrambled["agent_states"].clone()
        states[..., [VX, VY]] = torch.randn(states[..., [VX, VY]].shape) * 30.0
        again = shown_cell_velocity(masker({**scrambled, "agent_states": states}), FUTURE)
        torch.testing.assert_close(again, fair, rtol=0, atol=1e-4)
    # the stored-velocity reference does read them (which is why it is only an upper reference)
    assert not torch.allclose(stored_velocity(masker({**batch, "agent_states": states}), FUTURE, 0.1),
                              stored_velocity(masker(batch), FUTURE, 0.1))


def test_constant_velocity_from_shown_cells_on_a_hand_built_track():
    # one agent moving 1 m a step along x; shown at steps 0 and 2 only, then occluded: from the shown
    # cells it moves 1 m a step from x = 2 at step 2, so at future step t it is at x = t
    batch = {key: value[:1] for key, value in loader_batch(0).items()}
    t = torch.arange(HISTORY + FUTURE, dtype=torch.float32)
    batch["agent_states"][0, 1] = 0.0
    batch["agent_states"][0, 1, :, 0] = t
    batch["agent_states"][0, 1, :, VX] = 50.0  # a stored velocity the shown cells contradict
    batch["agent_valid"][0, 1] = True
    batch["visibility"][0, 1] = OCC
    batch["visibility"][0, 1, [0, 2]] = VIS
    batch["visibility"][0, 0, :] = VIS
    batch["ego_index"][0] = 2
    masked = Masker(MaskConfig(task="occlusion"))(batch)
    fair = shown_cell_velocity(masked, FUTURE)[0, 0, 1]  # [Tf, 2], in the masked batch's scene frame
    # the scene frame is the focal's last shown cell: compare displacements, which are frame-free up to a rotation
    steps = fair[1:] - fair[:-1]
    torch.testing.assert_close(steps.norm(dim=-1), torch.ones(FUTURE - 1), rtol=0, atol=1e-4)
    start = fair[0] - (masked["input_states"][0, 1, 2, :2])
    torch.testing.assert_close(start.norm(), torch.tensor(float(HISTORY - 2)), rtol=0, atol=1e-4)


def _out(**fields):
    base = dict(agents=torch.ones(1, 5, dtype=torch.bool), has_future=torch.ones(1, 5, dtype=torch.bool))
    base.update({key: torch.tensor([value]) for key, value in fields.items()})
    return base


def test_subsets_on_a_hand_built_scene():
    # five agents: 0 never occluded; 1 occluded once, seen now; 2 occluded now with 3 shown cells and
    # 7 hidden; 3 occluded with 1 shown cell; 4 occluded but never shown (no agent for the model)
    out = _out(occluded_in_history=[False, True, True, True, True],
               occluded_now=[False, False, True, True, True],
               history_shown=[10, 9, 3, 1, 0],
               history_hidden=[0, 1, 7, 9, 10])
    masks = {name: mask[0].tolist() for name, mask in subset_masks(out).items()}
    assert set(masks) == set(SUBSETS)
    assert masks["occluded"] == [False, True, True, True, False]
    assert masks["current_occluded"] == [False, False, True, True, False]
    assert masks["hidden_5"] == [False, False, True, True, False]
    assert masks["few_shown"] == [False, False, False, True, False]
    # an agent without a future, or not scored, is in no subset
    out["has_future"][0, 2] = False
    out["agents"][0, 3] = False
    assert not any(mask[0, 2] or mask[0, 3] for mask in subset_masks(out).values())
