"""Which vehicle is a window's ego: any vehicle (``random``) or one whose future constrains others
(``interacting``), for conditional prediction, where the model is given the ego's planned future.

An interacting ego satisfies one of two rules, checked in this order, on the window's scored agents
(valid at the last history step and over the whole future):

* ``leader``: some agent follows it in lane at the last history step: on the same SUMO lane, behind
  it, with at most ``FOLLOW_DISTANCE`` from its front bumper to the ego's rear (SUMO's lanes decide,
  not positions, which in curves and at merges cannot tell who follows whom);
* ``crossing``: some agent's true future path crosses or merges with the ego's: the two paths come
  within ``CROSSING_DISTANCE`` at future steps, and either they meet at an angle of at least
  ``SAME_DIRECTION`` (a crossing: whoever goes first) or, going the same way, the agent reaches the
  shared stretch after the ego (it merges in behind it; an agent the ego follows does not count).

Units: metres, radians, steps of the simulation's time step.
"""

from __future__ import annotations

import math

import numpy as np

from rmp.data.sumo.traffic import Tracks
from rmp.scenario import HEADING, LENGTH, VX, VY, X, Y, wrap_angle


EGO_POLICIES: tuple[str, ...] = ("random", "interacting")
EGO_RULES: tuple[str, ...] = ("random", "leader", "crossing")  # what chose a window's ego

FOLLOW_DISTANCE = 30.0  # metres from a follower's front bumper to the ego's rear, same lane
CROSSING_DISTANCE = 2.0  # metres between box centres where two future paths meet
SAME_DIRECTION = math.radians(30.0)  # headings closer than this at the meeting: the same way


def check_ego_policy(ego: str) -> str:
    """``ego`` if it names an ego policy, else a ``ValueError`` naming the choices."""
    if ego not in EGO_POLICIES:
        raise ValueError(f"unknown ego policy {ego!r}; expected one of {', '.join(EGO_POLICIES)}")
    return ego


def in_lane_followers(tracks: Tracks, agents: np.ndarray, ego: int, step: int) -> np.ndarray:
    """[N] bool: which of the tracks ``agents`` [N] follow track ``ego`` in lane at ``step``: on its
    lane, behind it, within ``FOLLOW_DISTANCE`` of its rear bumper. All False without lane data."""
    agents = np.asarray(agents, dtype=np.int64)
    if not tracks.has_lanes:
        return np.zeros(len(agents), dtype=bool)
    rows, valid = tracks.rows(np.append(agents, ego), np.array([step]))
    rows, valid = rows[:, 0], valid[:, 0]
    lane, position = tracks.lane[rows], tracks.lane_position[rows].astype(np.float64)
    if not valid[-1] or lane[-1] < 0:
        return np.zeros(len(agents), dtype=bool)
    rear = position[-1] - float(tracks.states[rows[-1], LENGTH])  # the ego's rear bumper on its lane
    behind = (position[:-1] < position[-1]) & (rear - position[:-1] <= FOLLOW_DISTANCE)
    return valid[:-1] & (lane[:-1] == lane[-1]) & behind & (agents != ego)


def path_crossers(states: np.ndarray, valid: np.ndarray, ego_index: int, history_steps: int) -> np.ndarray:
    """[N] bool: agents whose future path crosses or merges with the ego's (module docstring).

    ``states`` [N, T, F], ``valid`` [N, T] of a window (``history_steps`` observed); only agents
    valid over the whole future can cross. The ego itself is False.
    """
    future = np.asarray(states[:, history_steps:], dtype=np.float64)  # [N, S, F]
    full = np.asarray(valid[:, history_steps:]).all(axis=1)  # [N]
    count, steps = future.shape[:2]
    if not full[ego_index] or steps == 0:
        return np.zeros(count, dtype=bool)
    paths = future[:, :, [X, Y]]  # [N, S, 2]
    distance = np.linalg.norm(paths[ego_index][None, :, None, :] - paths[:, None, :, :], axis=-1)  # [N, S ego, S agent]
    meet = distance <= CROSSING_DISTANCE
    closest = distance.reshape(count, -1).argmin(axis=1)  # [N] the pair of steps where the paths are closest
    ego_step, agent_step = np.divmod(closest, steps)
    angle = np.abs(wrap_angle(future[ego_index, ego_step, HEADING] - future[np.arange(count), agent_step, HEADING]))
    ego_first = np.argmax(meet.any(axis=2), axis=1)  # [N] first ego step on the shared stretch
    agent_first = np.argmax(meet.any(axis=1), axis=1)  # [N] first agent step on it
    crosses = full & meet.any(axis=(1, 2)) & ((angle >= SAME_DIRECTION) | (agent_first > ego_first))
    crosses[ego_index] = False
    return crosses


def constant_velocity_error(states: np.ndarray, ego_index: int, history_steps: int, time_step: float) -> float:
    """Metres between the ego's last future position and constant velocity from its last history
    state (``states`` [N, T, F] with vx, vy in m/s)."""
    last = states[ego_index, history_steps - 1]
    horizon = (states.shape[1] - history_steps) * time_step
    predicted = np.array([last[X] + last[VX] * horizon, last[Y] + last[VY] * horizon], dtype=np.float64)
    return float(np.linalg.norm(states[ego_index, -1, [X, Y]].astype(np.float64) - predicted))
