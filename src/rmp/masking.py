"""Every mask of the project: the pretraining profiles and the task masks, one mechanism.

A mask is a boolean over a batch's agents x time grid, ``[B, N, T]``, history and future
together: True = the cell is *shown* to the network. Masks compose with logical operations
(``&`` hides what either hides, ``|`` shows what either shows), and a mask is always combined
with validity by ``apply_mask``: a cell that does not exist in the data is never shown. A hidden
cell reaches the network with all features zero and its validity flag cleared, exactly like a
missing one.

Every mask also defines the loss target, the valid cells that are scored (``loss_target``):

* ``"hidden"``: the valid cells the mask hid (MAE style: reconstruct what was taken away);
* ``"all"``: every valid cell, shown or not (what the RMP authors' code does).

Pretraining profiles (``ratio`` = expected share of cells hidden, any value in (0, 1)):

* ``pointwise_mask``: each cell hidden independently with probability ``ratio``;
* ``patchwise_mask``: each agent's track is cut into contiguous, non-overlapping time patches
  whose size is drawn per agent from ``[min_steps, max_steps]``, and whose grid starts at a random
  phase; each patch is hidden independently with probability ``ratio``;
* ``time_mask``: whole timesteps hidden for all agents at once, each with probability ``ratio``.

Why a per-patch probability and not "hide round(ratio * patches) patches" as the authors' code
does (one patch size per batch, leftover tail always hidden): with one independent decision per
cell or patch, *every* cell is hidden with probability exactly ``ratio``, whatever the horizon,
the patch size, the phase or which cells are valid. So the realised share of hidden valid cells
equals ``ratio`` in expectation for every sample, including horizons that are not a multiple of
the patch size and partially valid tracks. The random phase keeps patch boundaries from always
falling on the history / future boundary (with 20 history steps and sizes 5 or 10 they would).

Task masks (no randomness):

* ``motion_mask``: every future cell hidden;
* ``conditional_mask``: every future cell hidden except the ego's (its plan is given);
* ``occlusion_mask``: every future cell hidden, and every history cell the ego could not see:
  labelled ``OCCLUDED``, and ``OUT_OF_VIEW`` too unless ``hide_out_of_view=False``. Out-of-view
  cells are hidden by default because the ego perceives them no more than occluded ones; the
  flag lets an experiment separate "behind an obstacle" from "beyond sensor range".
  ``UNKNOWN`` (unlabelled) cells are left shown.

Reproducibility. Random masks come from a counter-based hash (splitmix64 finaliser in vectorised
int64 torch ops) of ``(seed, epoch, sample index, agent row, step)``, never from a stateful
generator. The mask of a sample therefore depends only on the seed, its row in the cache
(``batch["index"]``) and the epoch / draw counter: not on the batch it lands in, its position
there, the batch size, the number of agent rows loaded, the device or the number of workers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from rmp.scenario import Visibility

TASKS: tuple[str, ...] = ("pretrain", "motion", "conditional", "occlusion")
PROFILES: tuple[str, ...] = ("pointwise", "patchwise", "time")
TARGET_POLICIES: tuple[str, ...] = ("hidden", "all")

# ----------------------------------------------------------------------------- the hash RNG

_MASK64 = (1 << 64) - 1


def _signed(value: int) -> int:
    """A 64-bit pattern as the int64 torch stores it."""
    value &= _MASK64
    return value - (1 << 64) if value >= 1 << 63 else value


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_MIX1 = _signed(0xBF58476D1CE4E5B9)
_MIX2 = _signed(0x94D049BB133111EB)
# independent streams for the separate random decisions
_STREAM_POINT = 1
_STREAM_TIME = 2
_STREAM_PATCH_SIZE = 3
_STREAM_PATCH_PHASE = 4
_STREAM_PATCH_HIDE = 5


def _shift_right(value: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic: it copies the sign bit)."""
    return (value >> bits) & ((1 << (64 - bits)) - 1)


def _mix(value: torch.Tensor) -> torch.Tensor:
    """The splitmix64 finaliser: a bijection of 64-bit words with good avalanche.

    int64 multiplication wraps modulo 2**64 in torch on CPU and CUDA, which is what it needs.
    """
    value = (value ^ _shift_right(value, 30)) * _MIX1
    value = (value ^ _shift_right(value, 27)) * _MIX2
    return value ^ _shift_right(value, 31)


def _mix_int(value: int) -> int:
    """``_mix`` on a Python int (unsigned 64-bit), for the scalar keys of a call."""
    value = ((value ^ (value >> 30)) * _MIX1) & _MASK64
    value = ((value ^ (value >> 27)) * _MIX2) & _MASK64
    return value ^ (value >> 31)


def hash_keys(keys: Sequence[torch.Tensor | int], device: torch.device | str | None = None) -> torch.Tensor:
    """Hash broadcastable int64 keys into one 64-bit word per element (int64 tensor).

    Each key is first mixed on its own, then folded into the running hash and mixed again, so
    the result is injective in the last key and changes completely when any key changes.
    Leading Python-int keys (seed, stream, epoch) are folded in plain Python, which gives the
    same bits and saves a dozen tiny tensor operations per key.
    """
    state = _GOLDEN & _MASK64
    position = 0
    while position < len(keys) and isinstance(keys[position], int):
        state = _mix_int(state ^ _mix_int((keys[position] + _GOLDEN) & _MASK64))
        position += 1
    hashed = torch.tensor(_signed(state), dtype=torch.int64, device=device)
    for key in keys[position:]:
        if isinstance(key, int):
            key = _signed(key)  # any Python int (a large seed too) as its low 64 bits
        key = torch.as_tensor(key, dtype=torch.int64, device=device)
        hashed = _mix(hashed ^ _mix(key + _GOLDEN))
    return hashed


def uniform(keys: Sequence[torch.Tensor | int], device: torch.device | str | None = None) -> torch.Tensor:
    """Uniforms in [0, 1) (float64, 53 random bits) that are a pure function of ``keys``."""
    return _shift_right(hash_keys(keys, device), 11).to(torch.float64) * (2.0**-53)


def _grid_keys(
    index: torch.Tensor, num_agents: int, num_steps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Broadcastable keys: sample [B, 1, 1], agent row [1, N, 1], step [1, 1, T]."""
    device = index.device
    sample = index.to(torch.int64).reshape(-1, 1, 1)
    agent = torch.arange(num_agents, dtype=torch.int64, device=device).reshape(1, -1, 1)
    step = torch.arange(num_steps, dtype=torch.int64, device=device).reshape(1, 1, -1)
    return sample, agent, step


def _check_ratio(ratio: float) -> float:
    ratio = float(ratio)
    if not 0.0 < ratio < 1.0:
        raise ValueError(f"mask ratio must be in (0, 1), got {ratio}")
    return ratio


# ----------------------------------------------------------------------------- pretraining profiles


def pointwise_mask(
    index: torch.Tensor, num_agents: int, num_steps: int, ratio: float, seed: int = 0, epoch: int = 0
) -> torch.Tensor:
    """Cells hidden independently with probability ``ratio``.

    ``index``: [B] int64 sample ids (``batch["index"]``). Returns shown [B, N, T] bool, not yet
    combined with validity (see ``apply_mask``).
    """
    ratio = _check_ratio(ratio)
    sample, agent, step = _grid_keys(index, num_agents, num_steps)
    draw = uniform([seed, _STREAM_POINT, epoch, sample, agent, step], index.device)  # [B, N, T]
    return draw >= ratio


def time_mask(
    index: torch.Tensor, num_agents: int, num_steps: int, ratio: float, seed: int = 0, epoch: int = 0
) -> torch.Tensor:
    """Whole timesteps hidden for all agents at once, each with probability ``ratio``.

    ``index``: [B] sample ids. Returns shown [B, N, T] bool (equal across the agent axis).
    """
    ratio = _check_ratio(ratio)
    sample, _, step = _grid_keys(index, num_agents, num_steps)
    draw = uniform([seed, _STREAM_TIME, epoch, sample, step], index.device)  # [B, 1, T]
    return (draw >= ratio).expand(-1, num_agents, -1)


def patch_steps(patch_seconds: tuple[float, float], time_step: float) -> tuple[int, int]:
    """A patch size range in seconds -> in steps at ``time_step`` seconds (0.5-1.0 s -> 5-10 at 10 Hz)."""
    low, high = (float(value) for value in patch_seconds)
    if time_step <= 0:
        raise ValueError(f"time_step must be positive, got {time_step}")
    if not 0 < low <= high:
        raise ValueError(f"patch_seconds must be (low, high) with 0 < low <= high, got {patch_seconds}")
    # round half up (Python's round() would send 12.5 steps to 12 and 13.5 to 14)
    min_steps = max(1, math.floor(low / time_step + 0.5))
    max_steps = max(min_steps, math.floor(high / time_step + 0.5))
    return min_steps, max_steps


def patch_layout(
    index: torch.Tensor,
    num_agents: int,
    num_steps: int,
    min_steps: int = 5,
    max_steps: int = 10,
    seed: int = 0,
    epoch: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """How ``patchwise_mask`` cuts each track into patches.

    Each agent row of each sample draws a patch size uniformly in ``[min_steps, max_steps]`` and a
    phase uniformly in ``[0, size - 1]``; patch ``k`` covers steps ``[k * size - phase,
    (k + 1) * size - phase)`` clipped to the horizon, so the first and last patches may be
    shorter than ``size`` and every other one has exactly ``size`` steps.

    Returns ``patch_id`` [B, N, T] int64 (0, 1, 2... along time; contiguous, non-overlapping) and
    ``patch_size`` [B, N] int64 (steps).
    """
    if not 1 <= min_steps <= max_steps:
        raise ValueError(f"patch sizes must satisfy 1 <= min_steps <= max_steps, got {min_steps}, {max_steps}")
    sample, agent, step = _grid_keys(index, num_agents, num_steps)
    span = max_steps - min_steps + 1
    size_draw = uniform([seed, _STREAM_PATCH_SIZE, epoch, sample, agent], index.device)  # [B, N, 1]
    size = min_steps + torch.clamp((size_draw * span).to(torch.int64), max=span - 1)
    phase_draw = uniform([seed, _STREAM_PATCH_PHASE, epoch, sample, agent], index.device)
    phase = torch.minimum((phase_draw * size).to(torch.int64), size - 1)  # [B, N, 1]
    patch_id = torch.div(step + phase, size, rounding_mode="floor")  # [B, N, T]
    return patch_id, size.squeeze(-1)


def patchwise_mask(
    index: torch.Tensor,
    num_agents: int,
    num_steps: int,
    ratio: float,
    seed: int = 0,
    epoch: int = 0,
    min_steps: int = 5,
    max_steps: int = 10,
) -> torch.Tensor:
    """Contiguous time patches per agent (layout: ``patch_layout``), each hidden with probability ``ratio``.

    ``index``: [B] sample ids; ``min_steps`` / ``max_steps``: patch size range in steps (see
    ``patch_steps``). Returns shown [B, N, T] bool, not yet combined with validity.
    """
    ratio = _check_ratio(ratio)
    patch_id, _ = patch_layout(index, num_agents, num_steps, min_steps, max_steps, seed, epoch)
    sample, agent, _ = _grid_keys(index, num_agents, num_steps)
    draw = uniform([seed, _STREAM_PATCH_HIDE, epoch, sample, agent, patch_id], index.device)  # [B, N, T]
    return draw >= ratio


# ----------------------------------------------------------------------------- task masks


def future_steps_mask(history_steps: torch.Tensor, num_agents: int, num_steps: int) -> torch.Tensor:
    """True on future cells: step >= history_steps of the sample. ``history_steps``: [B]. Returns [B, N, T]."""
    step = torch.arange(num_steps, device=history_steps.device).reshape(1, 1, -1)
    future = step >= history_steps.to(torch.int64).reshape(-1, 1, 1)  # [B, 1, T]
    return future.expand(-1, num_agents, -1)


def agent_rows(rows: torch.Tensor, num_agents: int, num_steps: int) -> torch.Tensor:
    """True on every cell of one agent row per sample. ``rows``: [B] (e.g. ``ego_index``). Returns [B, N, T]."""
    agent = torch.arange(num_agents, device=rows.device).reshape(1, -1, 1)
    selected = agent == rows.to(torch.int64).reshape(-1, 1, 1)  # [B, N, 1]
    return selected.expand(-1, -1, num_steps)


def motion_mask(history_steps: torch.Tensor, num_agents: int, num_steps: int) -> torch.Tensor:
    """Motion prediction: the history is shown, every future cell hidden.

    ``history_steps``: [B]. Returns shown [B, N, T] bool.
    """
    return ~future_steps_mask(history_steps, num_agents, num_steps)


def conditional_mask(
    history_steps: torch.Tensor, ego_index: torch.Tensor, num_agents: int, num_steps: int
) -> torch.Tensor:
    """Conditional prediction: every future cell hidden except the ego's, whose future is given.

    ``history_steps``, ``ego_index``: [B]. Returns shown [B, N, T] bool.
    """
    return motion_mask(history_steps, num_agents, num_steps) | agent_rows(ego_index, num_agents, num_steps)


def occlusion_mask(
    history_steps: torch.Tensor, visibility: torch.Tensor, hide_out_of_view: bool = True
) -> torch.Tensor:
    """Occlusion handling: every future cell hidden, and each history cell the ego could not see.

    ``history_steps``: [B]; ``visibility``: [B, N, T] int8 ``Visibility`` labels. History cells
    labelled ``OCCLUDED`` are hidden, ``OUT_OF_VIEW`` ones too when ``hide_out_of_view``;
    ``VISIBLE`` and ``UNKNOWN`` ones are shown. Returns shown [B, N, T] bool.
    """
    if visibility.dim() != 3:
        raise ValueError(f"visibility must be [B, N, T], got shape {tuple(visibility.shape)}")
    _, num_agents, num_steps = visibility.shape
    unseen = visibility == int(Visibility.OCCLUDED)
    if hide_out_of_view:
        unseen = unseen | (visibility == int(Visibility.OUT_OF_VIEW))
    return motion_mask(history_steps, num_agents, num_steps) & ~unseen


# ----------------------------------------------------------------------------- applying a mask


def apply_mask(
    agent_states: torch.Tensor, agent_valid: torch.Tensor, shown: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Combine a mask with validity and blank the hidden cells.

    ``agent_states``: [B, N, T, F]; ``agent_valid``, ``shown``: [B, N, T] bool (``shown`` may
    broadcast). Returns ``(shown & agent_valid, input_states)``: the cells the network sees, [B, N,
    T] bool, and the states with every other cell set to zero, [B, N, T, F].
    """
    if agent_states.shape[:3] != agent_valid.shape:
        raise ValueError(
            f"agent_states {tuple(agent_states.shape)} and agent_valid {tuple(agent_valid.shape)} do not match"
        )
    visible = shown.to(torch.bool) & agent_valid.to(torch.bool)
    # where() rather than a product, so a NaN in a hidden cell cannot leak through as NaN * 0
    input_states = torch.where(visible.unsqueeze(-1), agent_states, agent_states.new_zeros(()))
    return visible, input_states


def loss_target(agent_valid: torch.Tensor, shown: torch.Tensor, policy: str = "hidden") -> torch.Tensor:
    """The cells the loss scores: ``"hidden"`` = valid cells the mask hid, ``"all"`` = every valid cell.

    ``agent_valid``, ``shown``: [B, N, T] bool. Returns [B, N, T] bool, never True on an invalid cell.
    """
    valid = agent_valid.to(torch.bool)
    if policy == "hidden":
        return valid & ~shown.to(torch.bool)
    if policy == "all":
        return valid.clone()
    raise ValueError(f"target policy must be one of {TARGET_POLICIES}, got {policy!r}")


def hidden_ratio(shown: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """Share of valid cells hidden, per sample: [B] float (NaN for a sample without valid cells)."""
    valid = agent_valid.to(torch.bool)
    hidden = (valid & ~shown.to(torch.bool)).flatten(1).sum(1)
    return hidden.to(torch.float64) / valid.flatten(1).sum(1).to(torch.float64)


# ----------------------------------------------------------------------------- configured masker


@dataclasses.dataclass
class MaskConfig:
    """Which mask a training stage uses.

    ``task``: ``"pretrain"`` (a random ``profile`` over history and future), ``"motion"``,
    ``"conditional"`` or ``"occlusion"``. ``ratio``: expected share of cells a profile hides, in
    (0, 1). ``patch_seconds``: patch size range of ``"patchwise"`` in seconds. ``target_policy``:
    ``"hidden"`` or ``"all"`` (see ``loss_target``). ``always_show_ego``: show every cell of the
    ego's row on top of the mask (any task). ``hide_out_of_view``: the occlusion task also hides
    ``OUT_OF_VIEW`` history cells. ``profile_on_task``: for a task other than ``"pretrain"``, also
    hide the profile's cells (shown = task AND profile), e.g. random history dropout on top of
    motion prediction.
    """

    task: str = "pretrain"
    profile: str = "pointwise"
    ratio: float = 0.5
    patch_seconds: tuple[float, float] = (0.5, 1.0)
    target_policy: str = "hidden"
    always_show_ego: bool = False
    hide_out_of_view: bool = True
    profile_on_task: bool = False

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"mask task must be one of {TASKS}, got {self.task!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"mask profile must be one of {PROFILES}, got {self.profile!r}")
        if self.target_policy not in TARGET_POLICIES:
            raise ValueError(f"target_policy must be one of {TARGET_POLICIES}, got {self.target_policy!r}")
        if len(tuple(self.patch_seconds)) != 2:
            raise ValueError(f"patch_seconds must be (low, high) in seconds, got {self.patch_seconds!r}")
        self.patch_seconds = (float(self.patch_seconds[0]), float(self.patch_seconds[1]))
        if self.uses_profile:
            self.ratio = _check_ratio(self.ratio)

    @property
    def uses_profile(self) -> bool:
        return self.task == "pretrain" or self.profile_on_task


_REQUIRED_KEYS = ("agent_states", "agent_valid", "index", "history_steps", "ego_index")


class Masker:
    """Draws the configured mask for a batch and applies it.

    ``Masker(config, seed, time_step)(batch, epoch)`` returns a new dict: the batch plus

    * ``shown`` [B, N, T] bool: the cells the network sees (already ``& agent_valid``);
    * ``input_states`` [B, N, T, F]: ``agent_states`` with every cell not shown set to zero;
    * ``target_mask`` [B, N, T] bool: the valid cells the loss scores (``config.target_policy``).

    ``agent_states`` and ``agent_valid`` stay the ground truth. ``epoch`` is the draw counter: the
    same (seed, sample index, epoch) always gives the same mask.
    """

    def __init__(self, config: MaskConfig | None = None, seed: int = 0, time_step: float = 0.1):
        self.config = config or MaskConfig()
        self.seed = int(seed)
        self.time_step = float(time_step)
        self.min_patch_steps, self.max_patch_steps = patch_steps(self.config.patch_seconds, self.time_step)

    def __repr__(self) -> str:
        return f"Masker({self.config}, seed={self.seed}, time_step={self.time_step})"

    def profile_mask(self, batch: Mapping[str, torch.Tensor], epoch: int = 0) -> torch.Tensor:
        """The configured random profile alone: shown [B, N, T] bool (not yet ``& agent_valid``)."""
        _, num_agents, num_steps = batch["agent_valid"].shape
        index = batch["index"]
        epoch = int(epoch)
        config = self.config
        if config.profile == "pointwise":
            return pointwise_mask(index, num_agents, num_steps, config.ratio, self.seed, epoch)
        if config.profile == "time":
            return time_mask(index, num_agents, num_steps, config.ratio, self.seed, epoch)
        return patchwise_mask(
            index, num_agents, num_steps, config.ratio, self.seed, epoch, self.min_patch_steps, self.max_patch_steps
        )

    def task_mask(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """The configured task's mask, shown [B, N, T] bool; ``None`` for ``"pretrain"``."""
        _, num_agents, num_steps = batch["agent_valid"].shape
        history = batch["history_steps"]
        task = self.config.task
        if task == "motion":
            return motion_mask(history, num_agents, num_steps)
        if task == "conditional":
            return conditional_mask(history, batch["ego_index"], num_agents, num_steps)
        if task == "occlusion":
            if "visibility" not in batch:
                raise KeyError(
                    "the occlusion task needs visibility labels (batch['visibility']); "
                    "label the cache first with `rmp label-occlusion`"
                )
            return occlusion_mask(history, batch["visibility"], self.config.hide_out_of_view)
        return None

    def shown_mask(self, batch: Mapping[str, torch.Tensor], epoch: int = 0) -> torch.Tensor:
        """The composed mask before validity: task AND profile, OR the ego row. [B, N, T] bool."""
        _check_batch(batch)
        _, num_agents, num_steps = batch["agent_valid"].shape
        shown = self.task_mask(batch)
        if self.config.uses_profile:
            profile = self.profile_mask(batch, epoch)
            shown = profile if shown is None else shown & profile
        assert shown is not None
        if self.config.always_show_ego:
            shown = shown | agent_rows(batch["ego_index"], num_agents, num_steps)
        return shown

    def __call__(self, batch: Mapping[str, Any], epoch: int = 0) -> dict[str, Any]:
        shown = self.shown_mask(batch, epoch)
        visible, input_states = apply_mask(batch["agent_states"], batch["agent_valid"], shown)
        out = dict(batch)
        out["shown"] = visible
        out["input_states"] = input_states
        out["target_mask"] = loss_target(batch["agent_valid"], visible, self.config.target_policy)
        return out


def _check_batch(batch: Mapping[str, Any]) -> None:
    missing = [key for key in _REQUIRED_KEYS if key not in batch]
    if missing:
        raise KeyError(f"batch lacks {missing} (a batch from rmp.data.loader has them)")
    valid = batch["agent_valid"]
    if valid.dim() != 3:
        raise ValueError(f"agent_valid must be [B, N, T], got shape {tuple(valid.shape)}")
    if batch["agent_states"].shape[:3] != valid.shape:
        raise ValueError(
            f"agent_states {tuple(batch['agent_states'].shape)} does not match agent_valid {tuple(valid.shape)}"
        )
    for key in ("index", "history_steps", "ego_index"):
        if batch[key].shape != valid.shape[:1]:
            raise ValueError(f"batch[{key!r}] must be [B] = [{valid.shape[0]}], got shape {tuple(batch[key].shape)}")
    if "visibility" in batch and batch["visibility"].shape != valid.shape:
        raise ValueError(f"visibility {tuple(batch['visibility'].shape)} does not match agent_valid {tuple(valid.shape)}")

