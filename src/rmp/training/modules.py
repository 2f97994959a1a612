"""Training stages as LightningModules around a plain ``nn.Module`` network.

``PretrainModule`` hides cells with a pretraining profile and scores the reconstruction of the
loss-target cells over history and future. ``TaskModule`` (fine-tuning and the scratch baseline)
hides cells with a task mask (motion, conditional, occlusion) and scores the future. Both share
the network, the loss and the optimiser set-up; the task lives in the mask only.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, Timer
from torch import nn


import math
import time

from rmp.losses import create_loss
from rmp.masking import MaskConfig, Masker
from rmp.metrics import agent_set, build_metrics
from rmp.models.autobot import gather_rows
from rmp.models.registry import create_model, is_joint
from rmp.scenario import Visibility


def scored_agents(config: dict[str, Any]) -> str:
    """The agent set a task model is scored on: ``eval.agents`` (focal / scored / all) for a joint
    model (scene-level modes), the focal agent for the others (``TaskModule.evaluation_agents``)."""
    return config["eval"]["agents"] if is_joint(config["model"]["name"]) else "focal"


# Lightning's mixed-precision plugin refuses gradient clipping with an optimizer that unscales
# gradients itself, as the fused AdamW does
_PLAIN_PRECISION = ("32-true", "32", "64-true", "64", "bf16-true", "16-true")


def adamw_kernel(params: list[torch.Tensor], precision: str | None = None) -> dict[str, bool]:
    """AdamW options: ``{"fused": True}`` (one kernel over every tensor) where PyTorch has it for the
    parameters' device (CUDA; CPU since PyTorch 2.4) and the precision plugin allows it, else none
    (PyTorch's default: foreach on CUDA, a loop over the tensors on CPU). The same update to float
    rounding; on CPU the loop's cost is per tensor (AutoBot-Ego, CPU preset, 150 tensors: 8.5 ms a
    step in the loop, 3.2 ms fused on an AVX2 CPU; ``benchmarks/optimizer_step.py``)."""
    devices = {param.device.type for param in params}
    cpu_fused = tuple(int(part) for part in torch.__version__.split(".")[:2]) >= (2, 4)
    supported = devices <= ({"cpu", "cuda"} if cpu_fused else {"cuda"})
    fused = precision in _PLAIN_PRECISION and supported and all(param.is_floating_point() for param in params)
    return {"fused": True} if fused else {}


def _mask_config(cfg: dict[str, Any]) -> MaskConfig:
    values = dict(cfg)
    values["patch_seconds"] = tuple(values.get("patch_seconds", (0.5, 1.0)))
    return MaskConfig(**values)


class _Stage(L.LightningModule):
    """Shared by all stages: network, masker, loss, optimiser, schedule."""

    def __init__(self, config: dict[str, Any], time_step: float = 0.1, history_steps: int = 20, future_steps: int = 30):
        super().__init__()
        # plain containers only, so checkpoints load with weights_only=True (no code unpickled)
        self.save_hyperparameters({"config": config, "time_step": time_step, "history_steps": history_steps, "future_steps": future_steps})
        self.config = config
        self.history_steps = history_steps
        self.future_steps = future_steps
        model_cfg = dict(config["model"])
        name = model_cfg.pop("name")
        self.network: nn.Module = create_model(name, **model_cfg)
        # scene-level modes over every agent (AutoBot-Joint) or one predicted agent per sample
        self.is_joint = bool(getattr(self.network, "joint", False))
        self.masker = Masker(_mask_config(config["mask"]), seed=int(config["seed"]), time_step=time_step)
        loss_cfg = dict(config["loss"])
        self.criterion = create_loss(loss_cfg.pop("name", "autobot"), **loss_cfg)
        self._fit_start = 0.0
        self._budget: tuple[float | None, float | None] | None = None  # (total steps, seconds), set on_train_start

    # ------------------------------------------------------------------ steps
    def decode_steps(self) -> torch.Tensor | None:
        """Steps the decoder produces: all of them for pretraining (and the 'all' target policy),
        only the future for a task scored on hidden cells (the task decoder)."""
        if self.config["stage"] == "pretrain" or self.config["mask"]["target_policy"] != "hidden":
            return None
        return torch.arange(self.history_steps, self.history_steps + self.future_steps, device=self.device)

    # the agents the network decodes: every row when pretraining (every agent's hidden cells are
    # reconstructed, whichever backbone), the backbone's own set for a task
    decode_agents: str | None = None

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.network(batch, steps=self.decode_steps(), agents=self.decode_agents)

    @staticmethod
    def _at_steps(values: torch.Tensor, output: dict[str, torch.Tensor]) -> torch.Tensor:
        """Cut a [B, N, T, ...] tensor to the steps the decoder produced."""
        steps = output.get("steps")
        return values if steps is None else values[:, :, steps]

    def _masked(self, batch: dict[str, torch.Tensor], train: bool) -> dict[str, torch.Tensor]:
        # evaluation masks are fixed (epoch 0) so every validation pass sees the same input; under
        # bf16-mixed only the network runs in autocast: the masks, the scene frame and the loss in fp32
        with torch.autocast(self.device.type, enabled=False):
            return self.masker(batch, epoch=self.current_epoch if train else 0)

    @staticmethod
    def _predicted_rows(batch: dict[str, torch.Tensor], output: dict[str, torch.Tensor]) -> slice:
        """The agent rows the output covers: every row, or the focal row 0 alone (N' = 1)."""
        return slice(None) if output["loc"].shape[2] == batch["agent_states"].shape[1] else slice(0, 1)

    def _loss(self, batch: dict[str, torch.Tensor], output: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        with torch.autocast(self.device.type, enabled=False):
            losses = self.criterion(output, self._at_steps(batch["agent_states"][..., :2], output), self._at_steps(batch["target_mask"], output))
        losses.pop("posterior", None)
        return losses

    def _training_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The loss terms of one training step on a masked batch."""
        return self._loss(batch, self(batch))

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        batch = self._masked(batch, train=True)
        losses = self._training_losses(batch)
        size = batch["agent_states"].shape[0]
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, batch_size=size, prog_bar=False)
        self.log("train_loss", losses["total"].detach(), batch_size=size, prog_bar=True, logger=False)
        return losses["total"]

    # ------------------------------------------------------------------ optimiser
    def _precision(self) -> str | None:
        """The trainer's resolved precision ("32-true", "bf16-mixed", ...), None without a trainer."""
        trainer = self._trainer
        return None if trainer is None else str(trainer.precision)

    def configure_optimizers(self):
        optim = self.config["optim"]
        scale, hold, prefixes = self._encoder_recipe()
        groups = []
        for encoder in (False, True) if prefixes else (False,):
            decay, no_decay = [], []
            for name, param in self.named_parameters():
                in_encoder = bool(prefixes) and name.removeprefix("network.").startswith(prefixes)
                if not param.requires_grad or in_encoder != encoder:
                    continue
                (no_decay if param.ndim <= 1 or "norm" in name or "embedding" in name else decay).append(param)
            lr = optim["lr"] * (scale if encoder else 1.0)
            groups += [{"params": decay, "weight_decay": optim["weight_decay"], "lr": lr, "encoder": encoder},
                       {"params": no_decay, "weight_decay": 0.0, "lr": lr, "encoder": encoder}]  # fmt: skip
        groups = [group for group in groups if group["params"]]
        params = [param for group in groups for param in group["params"]]
        optimizer = torch.optim.AdamW(groups, lr=optim["lr"], eps=optim["adam_eps"], **adamw_kernel(params, self._precision()))
        schedule = optim.get("schedule", "cosine")
        # the schedules that set the rate at every step, as factors of optim.lr
        stepwise = {"cosine": self._cosine_factor, "plateau": self._plateau_factor, "constant": lambda step: 1.0}
        if schedule == "multistep":
            milestones = list(optim["milestones"] or [])
            if not milestones:
                return optimizer
            scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=optim["gamma"])
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}
        if schedule not in stepwise:
            raise ValueError(f"optim.schedule must be cosine, multistep, constant or plateau, got {schedule!r}")
        base = stepwise[schedule]
        if not hold and schedule == "constant":
            return optimizer
        # with ``hold`` the encoder's groups wait ``hold`` steps at 0, then follow the schedule
        factors = [(lambda step: 0.0 if step < hold else base(step)) if group["encoder"] else base for group in groups] if hold else base
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factors)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _encoder_recipe(self) -> tuple[float, int, tuple[str, ...]]:
        """(learning-rate scale, warm-up steps, parameter prefixes) of the pretrained encoder in a
        fine-tuning run (``finetune.encoder_lr_scale``, ``encoder_warmup_steps``); no prefixes (one set
        of groups for every parameter) where the recipe changes nothing or the stage is not fine-tuning."""
        tune = self.config.get("finetune") or {}
        if self.config.get("stage") != "finetune":
            return 1.0, 0, ()
        scale, hold = float(tune.get("encoder_lr_scale", 1.0)), int(tune.get("encoder_warmup_steps", 0))
        if scale == 1.0 and hold == 0:
            return scale, hold, ()
        return scale, hold, tuple(self.network.encoder_prefixes)

    def budget_progress(self) -> float:
        """How far training is through its budget, in [0, 1]: the larger of the share of steps done
        (``trainer.max_steps`` or the epochs' batches) and of the wall-clock budget used
        (``trainer.max_time``), so a schedule fits a time-limited run as well as a step-limited one.
        The budget is read once, when training starts (``on_train_start``); a resumed run goes on
        from where its time had got to."""
        if self._budget is None:
            return 0.0
        total_steps, seconds = self._budget
        progress = self.global_step / total_steps if total_steps else 0.0
        if seconds:
            progress = max(progress, self._train_seconds() / seconds)
        return min(progress, 1.0)

    def _train_seconds(self) -> float:
        """Seconds in training: the trainer's Timer (which counts the earlier starts of a resumed run,
        as its ``max_time`` stop does), else since this start."""
        for callback in self.trainer.callbacks:
            if isinstance(callback, Timer):
                return float(callback.time_elapsed("train"))
        return time.monotonic() - self._fit_start

    def _cosine_factor(self, step: int) -> float:
        """Linear warm-up over ``optim.warmup_steps``, then a cosine decay to ``optim.min_lr_ratio``."""
        optim = self.config["optim"]
        warmup = int(optim.get("warmup_steps", 0) or 0)
        if step < warmup:
            return (step + 1) / warmup
        floor = float(optim.get("min_lr_ratio", 0.01))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * self.budget_progress()))

    def _plateau_factor(self, step: int) -> float:
        """``optim.schedule=plateau``: the linear warm-up over ``optim.warmup_steps``, then the scale the
        ``LearningRateOnPlateau`` callback of the trainer holds (1 until validation stops improving)."""
        warmup = int(self.config["optim"].get("warmup_steps", 0) or 0)
        if step < warmup:
            return (step + 1) / warmup
        trainer = self._trainer
        for callback in [] if trainer is None else trainer.callbacks:
            if isinstance(callback, LearningRateOnPlateau):
                return callback.scale
        return 1.0

    def on_train_start(self) -> None:
        total = float(self.trainer.estimated_stepping_batches)  # recomputed by Lightning on each access
        limit = self.config["trainer"].get("max_time")
        self._budget = (max(total, 1.0) if math.isfinite(total) else None, max(_seconds(limit), 1.0) if limit else None)
        self._fit_start = time.monotonic()


class LearningRateOnPlateau(Callback):
    """The ``plateau`` schedule's state: after every ``patience`` validations in a row without an
    improvement of ``monitor`` (the best checkpoint's metric), ``scale`` (the learning rate's factor)
    is multiplied by ``factor``, down to ``floor`` (``optim.min_lr_ratio``). Under early stopping with a
    larger patience a run so anneals before it stops: patience 10 and 3 here halve the rate three
    times. Kept in checkpoints, so a resumed run goes on at the scale it had."""

    def __init__(self, monitor: str, mode: str = "min", patience: int = 3, factor: float = 0.5, floor: float = 0.01):
        if mode not in ("min", "max"):
            raise ValueError(f"mode must be min or max, got {mode!r}")
        self.monitor, self.mode, self.patience, self.factor, self.floor = monitor, mode, patience, factor, floor
        self.scale, self.best, self.wait = 1.0, None, 0

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or self.monitor not in trainer.callback_metrics:
            return
        value = float(trainer.callback_metrics[self.monitor])
        if not math.isfinite(value):
            return
        if self.best is None or (value < self.best if self.mode == "min" else value > self.best):
            self.best, self.wait = value, 0
            return
        self.wait += 1
        if self.wait >= self.patience:
            self.scale, self.wait = max(self.scale * self.factor, self.floor), 0

    def state_dict(self) -> dict[str, Any]:
        return {"scale": self.scale, "best": self.best, "wait": self.wait}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.scale, self.best, self.wait = float(state_dict["scale"]), state_dict["best"], int(state_dict["wait"])


def plateau_schedule(config: dict[str, Any], monitor: str, mode: str) -> LearningRateOnPlateau | None:
    """The ``LearningRateOnPlateau`` callback of a config with ``optim.schedule=plateau``, else None."""
    optim = config["optim"]
    if optim.get("schedule") != "plateau":
        return None
    given = {key: optim[f"plateau_{key}"] for key in ("patience", "factor") if optim.get(f"plateau_{key}") is not None}
    return LearningRateOnPlateau(monitor, mode, floor=float(optim.get("min_lr_ratio", 0.01)), **given)  # the rest: its defaults


class PretrainModule(_Stage):
    """Random-mask pretraining: K completions of every agent over every step.

    With ``pretrain.decode_rows = R`` (AutoBot-Ego) a training step decodes R random rows per scene,
    drawn among the agents with a loss-target cell, instead of all of them (every row is its own ego,
    so the cost grows with the rows decoded); every agent is still reconstructed, on average R / N of
    the steps. Validation decodes every real row (packed: padding rows cost nothing).
    """

    decode_agents = "all"

    def training_rows(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """[B, R] rows to decode in this training step, or None (every row)."""
        rows = (self.config.get("pretrain") or {}).get("decode_rows")
        agents = batch["agent_mask"].shape[1]
        if rows is None or int(rows) >= agents:
            return None
        eligible = batch["agent_mask"] & batch["target_mask"].any(dim=-1)  # [B, N]
        # random order among the eligible rows, the others after them
        score = torch.rand(eligible.shape, device=eligible.device) + eligible.to(torch.float32)
        return score.topk(int(rows), dim=1).indices  # [B, R]

    def _training_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        rows = None if self.is_joint else self.training_rows(batch)
        if rows is None:
            return super()._training_losses(batch)
        output = self.network(batch, steps=self.decode_steps(), agents=rows)
        return self._loss({key: gather_rows(batch[key], rows) for key in ("agent_states", "target_mask")}, output)

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        batch = self._masked(batch, train=False)
        output = self(batch)
        losses = self._loss(batch, output)
        rows = self._predicted_rows(batch, output)
        # reconstruction error of the best mode on the hidden cells of the agents the model sees
        hidden = batch["agent_valid"][:, rows] & ~batch["shown"][:, rows] & batch["agent_mask"][:, rows, None]
        error = (output["loc"] - batch["agent_states"][:, None, rows, :, :2]).norm(dim=-1)  # [B, K, N, T]
        if output["mode_logits"].ndim == 3:  # per-agent modes: the best mode of each agent
            per_agent = (error * hidden[:, None]).sum(-1) / hidden.sum(-1).clamp(min=1)[:, None]  # [B, K, N]
            best = per_agent.min(dim=1).values  # [B, N]
            has = hidden.any(-1)
            value = (best * has).sum() / has.sum().clamp(min=1)
        else:
            per_mode = (error * hidden[:, None]).sum(dim=(2, 3)) / hidden.sum(dim=(1, 2)).clamp(min=1)[:, None]
            value = per_mode.min(dim=1).values.mean()
        size = batch["agent_states"].shape[0]
        self.log("val/loss", losses["total"], batch_size=size, prog_bar=True, sync_dist=True)
        self.log("val/hidden_min_ade", value, batch_size=size, prog_bar=True, sync_dist=True)


PROGRESS_BAR_METRICS = ("min_ade", "min_fde", "mr")  # at the model's K, beside val/loss and train_loss


class TaskModule(_Stage):
    """A task model (motion / conditional / occlusion prediction): fine-tuned or from scratch."""

    def __init__(self, config: dict[str, Any], time_step: float = 0.1, history_steps: int = 20, future_steps: int = 30):
        super().__init__(config, time_step, history_steps, future_steps)
        eval_cfg = config["eval"]
        self.val_metrics = build_metrics(
            k=int(config["model"]["num_modes"]), convention=eval_cfg["convention"], joint=self.is_joint,
            miss_threshold=float(eval_cfg["miss_threshold"]), prefix="val/", time_step=time_step,
            future_steps=future_steps,
        )
        self.test_metrics = self.val_metrics.clone(prefix="test/")

    def evaluation_agents(
        self, batch: dict[str, torch.Tensor], output: dict[str, torch.Tensor], require_future: bool = True
    ) -> torch.Tensor:
        """[B, N'] which predicted rows are scored: focal, scored or all agents with a future, among
        the agents the model sees (a shown cell) and the samples that count for the task.
        ``require_future=False``: the same set without the future condition."""
        rows = self._predicted_rows(batch, output)
        has_future = batch["agent_mask"][:, rows]
        if require_future:
            has_future = has_future & batch["agent_valid"][:, rows, self.history_steps :].any(dim=-1)
        # a marginal model told to decode every row (``decode_agents``) is scored on eval.agents too
        which = scored_agents(self.config) if self.decode_agents is None else self.config["eval"]["agents"]
        agents = agent_set(which, batch["scored"][:, rows], has_future)
        if self.config["mask"]["task"] == "conditional" and agents.shape[1] > 1:
            ego = batch["ego_index"]
            agents[torch.arange(len(ego)), ego] = False  # the ego's future is given, not predicted
        return agents & batch["task_sample"][:, None]

    def future_outputs(self, batch: dict[str, torch.Tensor], output: dict[str, torch.Tensor]):
        rows = self._predicted_rows(batch, output)
        h = self.history_steps
        steps = output.get("steps")
        if steps is None:
            prediction = output["loc"][:, :, :, h:]
        else:
            if not torch.equal(steps[steps >= h], torch.arange(h, h + self.future_steps, device=steps.device)):
                raise ValueError("the decoder did not produce every future step")
            prediction = output["loc"][:, :, :, steps >= h]
        prediction = prediction.float()  # [B, K, N', Tf, 2]
        truth = batch["agent_states"][:, rows, h:, :2]
        valid = batch["agent_valid"][:, rows, h:]
        probabilities = output["mode_logits"].float().softmax(dim=-1)  # [B, K] or per agent [B, N', K]
        return prediction, probabilities, truth, valid

    def _evaluate(self, batch: dict[str, torch.Tensor], metrics, stage: str) -> None:
        batch = self._masked(batch, train=False)
        output = self(batch)
        losses = self._loss(batch, output)
        prediction, probabilities, truth, valid = self.future_outputs(batch, output)
        agents = self.evaluation_agents(batch, output)
        metrics.update(prediction, probabilities, truth, valid, agents)
        size = batch["agent_states"].shape[0]
        self.log(f"{stage}/loss", losses["total"], batch_size=size, prog_bar=stage == "val", sync_dist=True)
        # every metric to the loggers, the headline ones on the progress bar too (the others repeat
        # them at another k, or in scene-level or brier form)
        for name, metric in metrics.items(keep_base=False):
            headline = stage == "val" and name.removeprefix(f"{stage}/") in PROGRESS_BAR_METRICS
            self.log(name, metric, batch_size=size, prog_bar=headline)

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, self.val_metrics, "val")

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, self.test_metrics, "test")

    def _given_rows(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B, N] rows with a shown future cell: the ego under conditional prediction, nobody else."""
        h = self.history_steps
        return (batch["shown"][:, :, h:] & batch["agent_valid"][:, :, h:]).any(dim=-1)

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        batch = self._masked(batch, train=False)
        output = self(batch)
        prediction, probabilities, truth, valid = self.future_outputs(batch, output)
        rows = self._predicted_rows(batch, output)
        result = {
            "prediction": prediction,
            "probabilities": probabilities,
            "truth": truth,
            "valid": valid,
            "agents": self.evaluation_agents(batch, output),
            # the evaluation set as known before the future: the benchmark's scored flags (or focal /
            # all) among the agents the model sees, whether or not a future cell is there
            "candidates": self.evaluation_agents(batch, output, require_future=False),
            "has_future": valid.any(dim=-1) & batch["agent_mask"][:, rows] & batch["task_sample"][:, None],
            "frame": batch["frame"],
            "index": batch["index"],
            # for the RMP paper's figures (``rmp.metrics.paper_displacement``): each row's valid history
            # cells, and the rows whose future the task gives (the ego under conditional prediction)
            "history_valid": batch["agent_valid"][:, rows, : self.history_steps].sum(dim=-1),
            "given": self._given_rows(batch)[:, rows],
        }
        if "visibility" in batch:
            history = batch["visibility"][:, rows, : self.history_steps]
            result["occluded_in_history"] = (history == int(Visibility.OCCLUDED)).any(dim=-1)
            # what the mask left of each agent's history: shown cells, and valid cells it hid (the
            # hard occlusion subsets of rmp.evaluation.occlusion); occluded at the current step
            shown = batch["shown"][:, rows, : self.history_steps]
            valid = batch["agent_valid"][:, rows, : self.history_steps]
            result["history_shown"] = shown.sum(dim=-1)
            result["history_hidden"] = (valid & ~shown).sum(dim=-1)
            result["occluded_now"] = history[..., -1] == int(Visibility.OCCLUDED)
        return result


def _seconds(limit: str | int | float) -> float:
    """A Lightning ``max_time`` ("DD:HH:MM:SS", or seconds) in seconds."""
    if isinstance(limit, (int, float)):
        return float(limit)
    parts = [float(part) for part in str(limit).split(":")]
    seconds = 0.0
    for part, unit in zip(reversed(parts), (1, 60, 3600, 86400)):
        seconds += part * unit
    return seconds


STAGES = {"pretrain": PretrainModule, "finetune": TaskModule, "scratch": TaskModule}
