"""The ``plateau`` learning-rate schedule: warm-up, then the rate halves (``optim.plateau_factor``) after
each ``optim.plateau_patience`` validations without improvement, so a run stopped on its plateau has
annealed first; its state survives a checkpoint."""

from types import SimpleNamespace

import pytest
import torch

from rmp.training.checkpoints import read_checkpoint
from rmp.training.commands import build_module, datamodule, fit
from rmp.training.config import load_config, to_dict
from rmp.training.modules import LearningRateOnPlateau, plateau_schedule

from tests.training.test_stages import tiny


def _validate(callback: LearningRateOnPlateau, values: list[float]) -> list[float]:
    scales = []
    for value in values:
        trainer = SimpleNamespace(sanity_checking=False, callback_metrics={"val/min_ade": torch.tensor(value)})
        callback.on_validation_end(trainer, None)
        scales.append(callback.scale)
    return scales


def test_the_rate_falls_after_each_patience_without_improvement_and_not_below_the_floor():
    callback = LearningRateOnPlateau("val/min_ade", "min", patience=3, factor=0.5, floor=0.1)
    # improvements at 1.0, 0.9; three misses halve; three more halve again; a new best keeps the scale
    scales = _validate(callback, [1.0, 0.9, 0.95, 0.9, 0.97, 0.96, 0.96, 0.96, 0.8, 0.85])
    assert scales == [1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25]
    assert callback.best == pytest.approx(0.8) and callback.wait == 1
    assert _validate(callback, [0.9] * 6)[-1] == 0.1  # 0.25 -> 0.125 -> the floor
    again = LearningRateOnPlateau("val/min_ade", "min", patience=3, factor=0.5, floor=0.1)
    again.load_state_dict(callback.state_dict())
    assert (again.scale, again.best, again.wait) == (callback.scale, callback.best, callback.wait)
    # a sanity check, a missing or a non-finite metric change nothing
    before = callback.state_dict()
    callback.on_validation_end(SimpleNamespace(sanity_checking=True, callback_metrics={"val/min_ade": torch.tensor(9.0)}), None)
    callback.on_validation_end(SimpleNamespace(sanity_checking=False, callback_metrics={}), None)
    _validate(callback, [float("nan")])
    assert callback.state_dict() == before
    higher = LearningRateOnPlateau("val/score", "max", patience=1, factor=0.5)
    higher.on_validation_end(SimpleNamespace(sanity_checking=False, callback_metrics={"val/score": torch.tensor(1.0)}), None)
    higher.on_validation_end(SimpleNamespace(sanity_checking=False, callback_metrics={"val/score": torch.tensor(0.5)}), None)
    assert higher.scale == 0.5


def test_the_schedule_reads_the_callback_after_the_warm_up(synthetic_root, tmp_path):
    overrides = tiny(synthetic_root, tmp_path / "run", "optim.schedule=plateau", "optim.warmup_steps=4", "optim.plateau_factor=0.25",
                     "optim.plateau_patience=2")
    config = to_dict(load_config(["sumo/autobot_ego/scratch.yaml"], overrides))
    callback = plateau_schedule(config, "val/min_ade", "min")
    assert (callback.patience, callback.factor, callback.floor) == (2, 0.25, 0.01)
    assert plateau_schedule(to_dict(load_config(["sumo/autobot_ego/scratch.yaml"])), "val/min_ade", "min") is None
    module = build_module(config, datamodule(config))
    module._trainer = SimpleNamespace(precision="32-true", callbacks=[callback])
    scheduler = module.configure_optimizers()["lr_scheduler"]["scheduler"]
    lr = config["optim"]["lr"]
    assert [module._plateau_factor(step) for step in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    callback.scale = 0.25
    for _ in range(6):
        scheduler.step()
    assert scheduler.get_last_lr()[0] == pytest.approx(lr * 0.25)


def test_bad_plateau_settings_are_refused():
    for overrides, match in ((["optim.schedule=plateau", "optim.plateau_factor=1.5"], "plateau_factor must be"),
                             (["optim.schedule=plateau", "optim.plateau_patience=0"], "plateau_patience must be"),
                             (["optim.plateau_patience=3"], "are for optim.schedule=plateau"),
                             (["optim.schedule=sometimes"], "optim.schedule must be one of")):
        with pytest.raises(ValueError, match=match):
            load_config(["sumo/autobot_ego/scratch.yaml"], overrides)


def test_a_run_on_its_plateau_anneals_before_it_stops_and_keeps_the_scale_in_its_checkpoint(synthetic_root, tmp_path):
    """Learning rate 0: validation cannot improve, so with patience 1 the scale halves at every
    validation after the first, and early stopping (patience 3) ends the run at its fourth."""
    run = fit(load_config(["sumo/autobot_ego/scratch.yaml"], tiny(
        synthetic_root, tmp_path / "flat", "optim.lr=0.0", "optim.schedule=plateau", "optim.plateau_patience=1",
        "trainer.max_steps=20", "trainer.max_epochs=100", "trainer.val_check_interval=2", "trainer.check_val_every_n_epoch=null",
        "trainer.limit_train_batches=2", "trainer.early_stopping.patience=3")))
    assert run["stopped"] == "plateau" and run["steps"] == 8
    state = read_checkpoint(run["last"])["callbacks"]["LearningRateOnPlateau"]
    assert state["scale"] == 0.125 and state["wait"] == 0
