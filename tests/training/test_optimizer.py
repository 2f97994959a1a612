"""The optimiser's kernel: fused AdamW where PyTorch and Lightning allow it, the same update as the loop."""

import copy
from types import SimpleNamespace

import pytest
import torch

from rmp.training.commands import build_module, datamodule, fit
from rmp.training.config import load_config, to_dict
from rmp.training.modules import adamw_kernel

from tests.training.test_stages import tiny


def _module(root, run_dir, precision: str):
    config = to_dict(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(root, run_dir, "optim.weight_decay=0.01")))
    data = datamodule(config)
    module = build_module(config, data)
    module._trainer = SimpleNamespace(precision=precision, current_epoch=0)  # what is read of a trainer here
    return module, data


def test_kernel_choice():
    cpu = [torch.nn.Parameter(torch.zeros(3))]
    assert adamw_kernel(cpu, "32-true") == {"fused": True}
    # Lightning's mixed-precision plugin refuses gradient clipping with an optimizer that unscales itself
    assert adamw_kernel(cpu, "bf16-mixed") == {} and adamw_kernel(cpu, "16-mixed") == {}
    assert adamw_kernel(cpu, None) == {}


def test_fused_adamw_takes_the_same_steps_as_the_loop(synthetic_root, tmp_path):
    torch.manual_seed(0)
    module, data = _module(synthetic_root, tmp_path / "a", "32-true")
    initial = copy.deepcopy(module.network.state_dict())
    fused_opt = module.configure_optimizers()["optimizer"]
    assert all(group["fused"] for group in fused_opt.param_groups)
    assert [group["weight_decay"] for group in fused_opt.param_groups] == [0.01, 0.0]
    loop_module = copy.deepcopy(module)
    loop_module._trainer = SimpleNamespace(precision="bf16-mixed", current_epoch=0)
    loop_opt = loop_module.configure_optimizers()["optimizer"]
    assert not any(group["fused"] or group["foreach"] for group in loop_opt.param_groups)
    data.setup("fit")
    batch = next(iter(data.train_dataloader()))
    for step in range(4):  # the same masks and losses for both, in fp32
        for net, optimizer in ((module, fused_opt), (loop_module, loop_opt)):
            torch.manual_seed(step)
            loss = net._training_losses(net._masked(batch, train=True))["total"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    for (name, fused), looped in zip(module.network.named_parameters(), loop_module.network.parameters()):
        torch.testing.assert_close(fused, looped, rtol=1e-5, atol=1e-6, msg=name)
    moved = [name for name, value in module.network.state_dict().items() if not torch.equal(value, initial[name])]
    assert len(moved) > 0.9 * len(initial)  # the steps did move the weights


@pytest.mark.parametrize("precision", ["32-true", "bf16-mixed"])
def test_training_with_gradient_clipping_runs_in_each_precision(synthetic_root, tmp_path, precision):
    run = fit(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(
        synthetic_root, tmp_path / precision, "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
        f"trainer.precision={precision}", "optim.grad_clip=1.0")))
    assert run["steps"] == 2 and run["precision"] == precision
