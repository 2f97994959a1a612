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
* ``time_mask``: whole timesteps hidden for all agents at once, each with probability ``ratio``;
* ``suffix_mask``: each agent row hides a random suffix (everything from a random cut step on),
  like forecasting from a random "now"; the hidden length is drawn per row with mean ``ratio * T``
  and kept in ``[1, T - 1]`` (``suffix_lengths``), so step 0 is always shown and step T - 1 always
  hidden. Cells late in the horizon are hidden more often than early ones: the share of *valid*
  cells hidden equals ``ratio`` only as far as validity is spread evenly over time;
* ``long_patch``: ``patchwise_mask`` with long patches (``MaskConfig.long_patch_seconds``,
  1.5-3 s by default), so hidden stretches are far from any shown cell, as in forecasting.

The paper's three profiles make pretraining mostly short interpolation (a hidden cell is a few steps
from a shown one of its agent); the last two hide long stretches (``benchmarks/mask_reach.py``).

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

The rule: nothing hidden or future reaches the model. A *shown* cell is a valid history cell that
the task shows (and, for pretraining, that the profile did not hide; future cells the task shows,
such as the ego's plan, count too). The model's inputs, the scene frame, the anchor of its
predictions and the set of agents it attends to are functions of the shown cells only:

* ``Masker`` zeroes every cell not shown (``apply_mask``), moves the batch into the frame of a shown
  cell (``scene_anchor_cell``: the focal agent's last shown history cell; ``reframe``) and sets
  ``agent_mask`` to "has a shown cell", so agents seen only in the future, or hidden for their whole
  history, do not exist for the model;
* velocity-like inputs are the displacement between shown cells (``shown_motion``), never a stored
  velocity channel, which would give a hidden predecessor as x_t - v_t dt;
* predictions are anchored on shown cells (``anchor_positions``: the nearest shown cell at or before
  each step, else the nearest after it, extrapolated with its shown displacement).

``tests/test_leakage.py`` enforces it for every backbone, task and pretraining profile: scrambling
every cell that is not shown leaves the outputs unchanged.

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
import torch.nn.functional as F

from rmp.scenario import HEADING, VX, VY, X, Y, Visibility

TASKS: tuple[str, ...] = ("pretrain", "motion", "conditional", "occlusion")
PROFILES: tuple[str, ...] = ("pointwise", "patchwise", "time", "suffix", "long_patch")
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
_STREAM_SUFFIX_LENGTH = 6
_STREAM_SUFFIX_ROUND = 7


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


def suffix_lengths(
    index: torch.Tensor, num_agents: int, num_steps: int, ratio: float, seed: int = 0, epoch: int = 0
) -> torch.Tensor:
    """How many trailing steps ``suffix_mask`` hides in each agent row: [B, N] int64 in ``[1, T - 1]``.

    The length is ``floor(X + U)``: X uniform on the widest interval centred on ``ratio * T`` that
    fits in ``[1, T - 1]`` (``ratio * T +- min(ratio * T - 1, T - 1 - ratio * T)``), U an independent
    uniform in [0, 1) (randomised rounding: E[floor(x + U)] = x for every x). So the expected
    length is ``ratio * T`` exactly and every row keeps step 0 shown and step T - 1 hidden. Needs
    ``1 <= ratio * T <= T - 1`` (ratio 0.25-0.75 for any T >= 4).
    """
    ratio = _check_ratio(ratio)
    mean = ratio * num_steps
    if not 1.0 <= mean <= num_steps - 1.0:
        raise ValueError(
            f"the suffix profile needs 1 <= ratio * T <= T - 1 (a shown and a hidden step per row), "
            f"got ratio {ratio} with T = {num_steps} steps"
        )
    half_width = min(mean - 1.0, num_steps - 1.0 - mean)
    sample, agent, _ = _grid_keys(index, num_agents, num_steps)
    length_draw = uniform([seed, _STREAM_SUFFIX_LENGTH, epoch, sample, agent], index.device)  # [B, N, 1]
    rounding_draw = uniform([seed, _STREAM_SUFFIX_ROUND, epoch, sample, agent], index.device)  # [B, N, 1]
    length = torch.floor(mean - half_width + 2.0 * half_width * length_draw + rounding_draw).to(torch.int64)
    return length.clamp(1, num_steps - 1).squeeze(-1)  # the clamp only guards float rounding


def suffix_mask(
    index: torch.Tensor, num_agents: int, num_steps: int, ratio: float, seed: int = 0, epoch: int = 0
) -> torch.Tensor:
    """Each agent row hides its last ``suffix_lengths`` steps: shown = step < T - length.

    The cut is on the grid and never looks at validity (a mask that did would tell the network
    where a hidden track ends). ``index``: [B] sample ids. Returns shown [B, N, T] bool, not yet
    combined with validity; along each row every hidden step comes after every shown one.
    """
    length = suffix_lengths(index, num_agents, num_steps, ratio, seed, epoch)  # [B, N]
    step = torch.arange(num_steps, device=index.device).reshape(1, 1, -1)
    return step < (num_steps - length)[..., None]  # [B, N, T]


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


# ----------------------------------------------------------------------------- what the model may see


def last_shown_index(shown: torch.Tensor) -> torch.Tensor:
    """For each cell, the latest shown step at or before it: [B, N, T] int64, -1 where none."""
    steps = torch.arange(shown.shape[-1], device=shown.device)
    return torch.cummax(torch.where(shown, steps, -1), dim=-1).values


def next_shown_index(shown: torch.Tensor) -> torch.Tensor:
    """For each cell, the earliest shown step at or after it: [B, N, T] int64, T where none."""
    num_steps = shown.shape[-1]
    steps = torch.arange(num_steps, device=shown.device)
    marked = torch.where(shown, steps, num_steps).flip(-1)
    return torch.cummin(marked, dim=-1).values.flip(-1)


def shown_motion(positions: torch.Tensor, shown: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step displacement of each shown cell from the agent's previous *shown* cell.

    ``positions`` [B, N, T, 2] (metres), ``shown`` [B, N, T]. Returns ``displacement`` [B, N, T, 2]
    (metres per step: (x_t - x_s) / (t - s), s the latest shown step before t) and ``known``
    [B, N, T] bool (a shown cell with an earlier shown cell); zero where not known. Built from shown
    cells only, so it can stand in for a velocity channel without revealing a hidden neighbour
    (a source velocity at a shown cell gives its hidden predecessor as x_t - v_t dt).
    """
    latest = last_shown_index(shown)  # [B, N, T]
    previous = F.pad(latest[..., :-1], (1, 0), value=-1)  # latest shown step strictly before t
    known = shown & (previous >= 0)
    source = torch.gather(positions, 2, previous.clamp(min=0)[..., None].expand_as(positions))  # [B, N, T, 2]
    steps = torch.arange(shown.shape[-1], device=shown.device)
    gap = (steps - previous).clamp(min=1).to(positions.dtype)  # [B, N, T]
    displacement = torch.where(known[..., None], (positions - source) / gap[..., None], positions.new_zeros(()))
    return displacement, known


def anchor_positions(
    positions: torch.Tensor,
    shown: torch.Tensor,
    steps: torch.Tensor | None = None,
    displacement: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each agent would be at each step if it kept moving as its shown cells say.

    The anchor of step t is x_s + d_s (t - s): s is the agent's nearest shown step at or before t
    (else the nearest one after t), x_s its position and d_s its displacement per step
    (``shown_motion``; zero when s has no earlier shown cell). For motion prediction s is the last
    history step, so the anchors are the constant-velocity extrapolation; inside a pretraining grid
    each hidden cell is anchored on its shown neighbours. A function of shown cells only.

    ``positions`` [B, N, T, 2], ``shown`` [B, N, T], ``steps`` [T'] int64 (None: all T). Returns
    ``anchor`` [B, N, T', 2], ``has_anchor`` [B, N] (the agent has a shown cell; else the anchor is
    zero) and ``ahead`` [B, N, T'] (|t - s| in steps: 0 on a shown cell, the horizon of an
    extrapolation elsewhere). ``displacement``: ``shown_motion(positions, shown)[0]`` when the caller
    has it already.
    """
    num_steps = shown.shape[-1]
    if displacement is None:
        displacement, _ = shown_motion(positions, shown)
    source = anchor_source(shown, steps)  # [B, N, T']
    has_anchor = shown.any(dim=-1)  # [B, N]
    if steps is None:
        steps = torch.arange(num_steps, device=shown.device)
    index = source[..., None].expand(*source.shape, 2)
    base = torch.gather(positions, 2, index)  # [B, N, T', 2]
    velocity = torch.gather(displacement, 2, index)
    ahead = (steps.to(source.device) - source).to(positions.dtype)  # [B, N, T']
    anchor = base + velocity * ahead[..., None]
    return torch.where(has_anchor[..., None, None], anchor, positions.new_zeros(())), has_anchor, ahead.abs()


def anchor_source(shown: torch.Tensor, steps: torch.Tensor | None = None) -> torch.Tensor:
    """The shown step each anchor comes from: the nearest shown step at or before t, else the nearest
    after (0 for an agent with no shown cell). ``shown`` [B, N, T], ``steps`` [T'] or None (all T);
    returns [B, N, T'] int64."""
    before, after = last_shown_index(shown), next_shown_index(shown)
    source = torch.where(before >= 0, before, after).clamp(0, shown.shape[-1] - 1)  # [B, N, T]
    return source if steps is None else source[..., steps]


def anchor_headings(headings: torch.Tensor, shown: torch.Tensor, steps: torch.Tensor | None = None) -> torch.Tensor:
    """The heading of the shown cell each anchor of ``anchor_positions`` comes from (the nearest shown
    step at or before t, else the nearest after): [B, N, T'] radians, 0 for an agent with no shown
    cell. ``headings`` [B, N, T] (only shown cells are read), ``shown`` [B, N, T], ``steps`` [T'] or
    None (all T). A function of shown cells only: the frame ``model.agent_frame_outputs`` predicts in."""
    heading = torch.gather(torch.where(shown, headings, headings.new_zeros(())), 2, anchor_source(shown, steps))
    return torch.where(shown.any(dim=-1, keepdim=True), heading, heading.new_zeros(()))


def scene_anchor_cell(shown: torch.Tensor, history_steps: torch.Tensor, ego_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cell that fixes the scene frame, chosen among shown cells only.

    In order: the focal agent's (row 0) last shown history step; else its earliest shown step; else
    the same for the ego's row; else the first agent with a shown cell. ``shown`` [B, N, T],
    ``history_steps`` / ``ego_index`` [B]. Returns ``row``, ``step`` [B] int64 and ``found`` [B] bool
    (False: nothing is shown, the frame stays as it is).
    """
    batch, num_agents, num_steps = shown.shape
    steps = torch.arange(num_steps, device=shown.device)
    history = steps[None, None] < history_steps.reshape(-1, 1, 1)  # [B, 1, T]
    last_history = torch.where(shown & history, steps, -1).amax(dim=-1)  # [B, N]
    first_any = torch.where(shown, steps, num_steps).amin(dim=-1)  # [B, N]
    step_of = torch.where(last_history >= 0, last_history, first_any)  # [B, N]
    has = shown.any(dim=-1)  # [B, N]
    arange = torch.arange(batch, device=shown.device)
    rows = torch.arange(num_agents, device=shown.device)
    first_row = torch.where(has, rows, num_agents).amin(dim=-1).clamp(max=num_agents - 1)  # [B]
    ego = ego_index.to(torch.int64).clamp(0, num_agents - 1)
    row = torch.where(has[:, 0], torch.zeros_like(ego), torch.where(has[arange, ego], ego, first_row))
    return row, step_of[arange, row].clamp(max=num_steps - 1), has.any(dim=-1)


def reframe(batch: Mapping[str, Any], row: torch.Tensor, step: torch.Tensor, found: torch.Tensor) -> dict[str, Any]:
    """Move a batch into the frame of one cell per sample (origin at its position, its heading on +x).

    Rigid, so distances (losses, metrics) are unchanged; ``frame`` (source-frame x, y, theta) is
    composed so predictions still go back to the source frame. Moves ``agent_states`` and
    ``input_states`` (positions, headings, velocities), ``map_points``; invalid cells stay zero.
    """
    states = batch["agent_states"]
    arange = torch.arange(states.shape[0], device=states.device)
    cell = states[arange, row, step]  # [B, F]
    zero = states.new_zeros(())
    origin = torch.where(found[:, None], cell[:, :2], zero)  # [B, 2]
    theta = torch.where(found, cell[:, HEADING], zero)  # [B]
    cos, sin = torch.cos(theta), torch.sin(theta)
    rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # [B, 2, 2], R(theta)

    def move(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:  # [B, N, T, F]
        out = values.clone()
        points = (values[..., [X, Y]] - origin[:, None, None]) @ rotation[:, None]  # R(-theta) (p - o)
        out[..., [X, Y]] = points
        out[..., [VX, VY]] = values[..., [VX, VY]] @ rotation[:, None]
        out[..., HEADING] = torch.remainder(values[..., HEADING] - theta[:, None, None] + math.pi, 2 * math.pi) - math.pi
        return torch.where(valid[..., None], out, zero)

    out = dict(batch)
    out["agent_states"] = move(states, batch["agent_valid"])
    if "input_states" in batch:
        out["input_states"] = move(batch["input_states"], batch["shown"])
    if "map_points" in batch:
        map_points = batch["map_points"]
        moved_map = (map_points - origin[:, None, None].to(map_points.dtype)) @ rotation[:, None].to(map_points.dtype)
        out["map_points"] = torch.where(batch["map_valid"][..., None], moved_map, map_points.new_zeros(()))
    if "frame" in batch:
        frame = batch["frame"].to(torch.float64)  # [B, 3]
        c, s = torch.cos(frame[:, 2]), torch.sin(frame[:, 2])
        ox, oy = origin[:, 0].double(), origin[:, 1].double()
        composed = torch.stack([frame[:, 0] + c * ox - s * oy, frame[:, 1] + s * ox + c * oy, frame[:, 2] + theta.double()], -1)
        composed[:, 2] = torch.remainder(composed[:, 2] + math.pi, 2 * math.pi) - math.pi
        out["frame"] = composed
    return out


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
    (0, 1). ``patch_seconds``: patch size range of ``"patchwise"`` in seconds;
    ``long_patch_seconds``: the same for ``"long_patch"`` (a dataclass default only: a training-config
    key would make every saved run config differ on ``--resume``). ``target_policy``:
    ``"hidden"`` or ``"all"`` (see ``loss_target``). ``always_show_ego``: show every cell of the
    ego's row on top of the mask (any task; under ``"occlusion"`` the ego is the labels' observer,
    ``occlusion_ego``). ``hide_out_of_view``: the occlusion task also hides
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
    long_patch_seconds: tuple[float, float] = (1.5, 3.0)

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
        if len(tuple(self.long_patch_seconds)) != 2:
            raise ValueError(f"long_patch_seconds must be (low, high) in seconds, got {self.long_patch_seconds!r}")
        self.long_patch_seconds = (float(self.long_patch_seconds[0]), float(self.long_patch_seconds[1]))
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
    * ``target_mask`` [B, N, T] bool: the valid cells the loss scores (``config.target_policy``),
      only for agents with a shown cell;
    * ``agent_mask`` [B, N] bool: replaced by "the agent has a shown cell" (an agent seen only in
      the future, or hidden for its whole history, does not exist for the model);
    * ``task_sample`` [B] bool: the sample is trained and scored on this task (False only for
      conditional prediction when the ego is the focal agent, whose future would be given).

    The batch is moved into the frame of a shown cell (``scene_anchor_cell`` / ``reframe``):
    ``agent_states``, ``input_states``, ``map_points`` and ``frame`` change together.

    ``agent_states`` and ``agent_valid`` stay the ground truth. ``epoch`` is the draw counter: the
    same (seed, sample index, epoch) always gives the same mask.
    """

    def __init__(self, config: MaskConfig | None = None, seed: int = 0, time_step: float = 0.1):
        self.config = config or MaskConfig()
        self.seed = int(seed)
        self.time_step = float(time_step)
        self.min_patch_steps, self.max_patch_steps = patch_steps(self.config.patch_seconds, self.time_step)
        self.min_long_patch_steps, self.max_long_patch_steps = patch_steps(self.config.long_patch_seconds, self.time_step)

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
        if config.profile == "suffix":
            return suffix_mask(index, num_agents, num_steps, config.ratio, self.seed, epoch)
        if config.profile == "long_patch":
            return patchwise_mask(
                index, num_agents, num_steps, config.ratio, self.seed, epoch, self.min_long_patch_steps, self.max_long_patch_steps
            )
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
            shown = shown | agent_rows(self.shown_ego(batch), num_agents, num_steps)
        return shown

    def shown_ego(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """[B] int64: the row ``always_show_ego`` shows. Under the occlusion task the ego is the
        observer whose view the labels take (``occlusion_ego``: another view's observer than the
        cache's ego); -1 (no row) where that observer was cut off (>= N) or the view has none.
        Otherwise ``ego_index``."""
        if self.config.task != "occlusion" or "occlusion_ego" not in batch:
            return batch["ego_index"]
        observer = batch["occlusion_ego"].to(torch.int64)
        num_agents = batch["agent_valid"].shape[1]
        return torch.where((observer >= 0) & (observer < num_agents), observer, torch.full_like(observer, -1))

    def __call__(self, batch: Mapping[str, Any], epoch: int = 0) -> dict[str, Any]:
        shown = self.shown_mask(batch, epoch)
        visible, input_states = apply_mask(batch["agent_states"], batch["agent_valid"], shown)
        out = dict(batch)
        out["shown"] = visible
        out["input_states"] = input_states
        # the scene frame comes from a shown cell (the cache's frame sits on the focal's last valid
        # history cell, which a pretraining or occlusion mask may hide)
        row, step, found = scene_anchor_cell(visible, batch["history_steps"], batch["ego_index"])
        out = reframe(out, row, step, found)
        # the agents that exist for the model are those with a shown cell
        out["agent_mask"] = visible.any(dim=-1)
        target = loss_target(batch["agent_valid"], visible, self.config.target_policy) & out["agent_mask"][..., None]
        # a sample counts for the task unless its ego is the focal agent under conditional
        # prediction: the focal's future would be given, so it is neither trained nor scored
        counts = torch.ones_like(batch["ego_index"], dtype=torch.bool)
        if self.config.task == "conditional":
            counts = batch["ego_index"] != 0
        out["task_sample"] = counts
        out["target_mask"] = target & counts[:, None, None]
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

