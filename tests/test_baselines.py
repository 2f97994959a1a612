import torch

from rmp.baselines import constant_velocity


def test_constant_velocity_extrapolates_from_the_last_observed_step():
    b, n, t, h = 1, 2, 6, 3
    states = torch.zeros(b, n, t, 7)
    valid = torch.zeros(b, n, t, dtype=torch.bool)
    valid[0, 0, :h] = True
    valid[0, 1, :2] = True  # last seen one step before the end of the history
    states[0, 0, 2, [0, 1, 3, 4]] = torch.tensor([5.0, 1.0, 2.0, 0.0])
    states[0, 1, 1, [0, 1, 3, 4]] = torch.tensor([0.0, 0.0, 0.0, -1.0])
    batch = {"agent_states": states, "agent_valid": valid, "history_steps": torch.tensor([h])}
    prediction = constant_velocity(batch, future_steps=3, time_step=0.5)
    assert prediction.shape == (1, 1, 2, 3, 2)
    torch.testing.assert_close(prediction[0, 0, 0, :, 0], torch.tensor([6.0, 7.0, 8.0]))
    torch.testing.assert_close(prediction[0, 0, 1, :, 1], torch.tensor([-1.0, -1.5, -2.0]))
