"""``optim.ema_decay``: an exponential moving average of the weights (Lightning's EMAWeightAveraging).
Validation and every checkpoint's ``state_dict`` hold the average, the live weights ride along for
``--resume``, and a resumed run continues the same average."""

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from rmp.training.checkpoints import read_checkpoint, slim_checkpoint
from rmp.training.commands import build_module, build_trainer, datamodule, fit
from rmp.training.config import load_config, to_dict

from tests.training.test_stages import tiny

DECAY = 0.8
EMA = [f"optim.ema_decay={DECAY}", "trainer.precision=32-true", "optim.lr=3e-3"]


class RecordWeights(Callback):
    """The live weights after every optimiser step (callbacks run in order: after the average's update)."""

    def __init__(self):
        self.steps = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.steps.append({name: value.detach().clone() for name, value in pl_module.state_dict().items()})


def _average(steps: list[dict], decay: float) -> dict:
    """AveragedModel's EMA by hand: the first update copies, each later one moves by (1 - decay)."""
    average = {name: value.clone() for name, value in steps[0].items()}
    for weights in steps[1:]:
        for name, value in weights.items():
            if value.is_floating_point():
                average[name] = decay * average[name] + (1 - decay) * value
    return average


def test_checkpoints_and_the_final_weights_hold_the_moving_average(synthetic_root, tmp_path):
    config = to_dict(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(
        synthetic_root, tmp_path / "run", *EMA, "trainer.max_steps=6", "trainer.max_epochs=100", "trainer.val_check_interval=3",
        "trainer.check_val_every_n_epoch=null", "trainer.limit_train_batches=3")))
    data = datamodule(config)
    module = build_module(config, data)
    recorder = RecordWeights()
    trainer = build_trainer(config, tmp_path / "run", extra_callbacks=[recorder])
    trainer.fit(module, datamodule=data)
    assert len(recorder.steps) == 6
    expected = _average(recorder.steps, DECAY)
    # after the fit the module holds the average of all 6 steps
    for name, value in module.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(value, expected[name], rtol=1e-5, atol=1e-6, msg=name)
    # last.ckpt (written at the validation after step 6): the average as the state_dict, the live
    # weights of step 6 beside it; the two differ, so the average is not the live model
    payload = read_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert payload["global_step"] == 6
    live = payload["current_model_state"]
    moved = 0
    for name, value in payload["state_dict"].items():
        if value.is_floating_point():
            torch.testing.assert_close(value, expected[name], rtol=1e-5, atol=1e-6, msg=name)
            torch.testing.assert_close(live[name], recorder.steps[-1][name], msg=name)
            moved += int(not torch.equal(value, live[name]))
    assert moved > 10
    # a slim checkpoint keeps the average only
    slim = slim_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt", tmp_path / "slim.ckpt")
    assert "current_model_state" not in read_checkpoint(tmp_path / "slim.ckpt") and slim is not None
    # validation read the average: the metric logged at step 6 is the 6-step average's (the live
    # weights of step 6 score otherwise)
    logged = float(trainer.callback_metrics["val/min_ade"])
    plain = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    assert float(plain.validate(module, datamodule=data, verbose=False)[0]["val/min_ade"]) == pytest.approx(logged, rel=1e-5)
    module.load_state_dict(live)
    assert float(plain.validate(module, datamodule=data, verbose=False)[0]["val/min_ade"]) != pytest.approx(logged, rel=1e-5)


def test_a_resumed_run_continues_the_same_average(synthetic_root, tmp_path):
    def run(folder, steps, resume=False):
        return fit(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(
            synthetic_root, tmp_path / folder, *EMA, f"trainer.max_steps={steps}", "trainer.max_epochs=100",
            "trainer.limit_train_batches=3")), resume=resume, allow_change=["trainer.max_steps"])

    straight = run("a", 6)
    run("b", 3)
    resumed = run("b", 6, resume=True)
    assert resumed["steps"] == straight["steps"] == 6
    a, b = read_checkpoint(straight["last"]), read_checkpoint(resumed["last"])
    for key in ("state_dict", "current_model_state"):
        for name, value in a[key].items():
            torch.testing.assert_close(b[key][name], value, rtol=1e-4, atol=1e-5, msg=f"{key}.{name}")
    assert int(b["averaging_state"]["n_averaged"]) == 6


def test_bad_decays_are_refused():
    for value in ("1.0", "0", "true", "-0.5"):
        with pytest.raises(ValueError, match="optim.ema_decay must be"):
            load_config(["sumo/autobot_ego/scratch.yaml"], [f"optim.ema_decay={value}"])
    assert load_config(["sumo/autobot_ego/scratch.yaml"]).optim.ema_decay is None
