"""Scripted episodes: braking, short stops and lane changes given to some vehicles through TraCI while
SUMO runs, so that a vehicle's future departs from constant velocity where traffic alone rarely makes
it (``rmp data sumo --ego interacting``). Only the commanded vehicle is scripted: the vehicles behind
it and beside it react in the simulation, which is what makes its plan matter to them.

Each whole second after ``EpisodeScript.begin``, every motor vehicle in the network that is neither
in an episode nor just out of one (``cooldown``) draws whether it starts one, at ``rate`` per second;
it does only if it moves at ``min_speed`` or more and has a follower in its lane within
``follower_distance`` (someone who has to react, and the relation ``rmp.data.sumo.egos`` looks for).
The draws come from a generator seeded with the run's seed and go over the vehicles in sorted id
order, and SUMO is deterministic for a seed, so the same seed gives the same episodes.

Kinds (``EPISODE_KINDS``, drawn with ``shares``):

* ``brake``: down to a fraction of its speed at a comfortable to firm deceleration, held a moment,
  then handed back to SUMO;
* ``stop``: the same down to standstill, held one to three seconds;
* ``lane_change``: a forced change to a neighbouring lane SUMO reports as free (it is made when safe);
  a vehicle without one brakes instead.

Units: metres, seconds, m/s, m/s^2.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Collection, Sequence

import numpy as np

from rmp.data.sumo.tools import SumoError, _environment, _tail, sumo_home


EPISODE_KINDS: tuple[str, ...] = ("brake", "stop", "lane_change")


@dataclasses.dataclass(frozen=True)
class Episode:
    """One scripted episode: ``vehicle`` (a SUMO id) was commanded at step ``start`` and handed back
    to SUMO at step ``end`` (steps of the simulation's time step from time 0)."""

    vehicle: str
    kind: str  # one of EPISODE_KINDS
    start: int
    end: int


@dataclasses.dataclass(frozen=True)
class EpisodeScript:
    """How often and how hard vehicles are scripted (see the module docstring)."""

    rate: float = 0.5  # episodes per second and vehicle that may start one
    begin: float = 0.0  # seconds: no episode starts before
    cooldown: float = 5.0  # seconds after an episode before the same vehicle gets another
    shares: tuple[float, float, float] = (0.45, 0.2, 0.35)  # brake, stop, lane_change
    min_speed: float = 2.0  # m/s: slower vehicles get no episode
    follower_distance: float = 30.0  # metres: a scripted vehicle has a follower in lane this close
    brake_fraction: tuple[float, float] = (0.0, 0.5)  # target speed over the current one
    brake_deceleration: tuple[float, float] = (1.5, 3.5)  # m/s^2
    brake_hold: tuple[float, float] = (0.5, 2.0)  # seconds at the target speed
    stop_deceleration: tuple[float, float] = (2.0, 4.0)  # m/s^2
    stop_hold: tuple[float, float] = (1.0, 3.0)  # seconds at standstill
    lane_change_time: float = 3.0  # seconds SUMO keeps trying (and then stays on the new lane)

    def __post_init__(self) -> None:
        if not self.rate >= 0.0:
            raise ValueError(f"episode rate must be >= 0 per second, got {self.rate}")
        if len(self.shares) != len(EPISODE_KINDS) or min(self.shares) < 0 or sum(self.shares) <= 0:
            raise ValueError(f"episode shares {self.shares}: expected {len(EPISODE_KINDS)} non-negative numbers, not all 0")


def _traci() -> Any:
    """SUMO's pure-Python TraCI client, shipped in ``SUMO_HOME/tools`` (appended to ``sys.path``, so an
    installed ``sumolib`` keeps precedence)."""
    tools = str(sumo_home() / "tools")
    if tools not in sys.path:
        sys.path.append(tools)
    try:
        import traci
    except ImportError as error:  # pragma: no cover - part of the eclipse-sumo package
        raise SumoError(f"TraCI not found in {tools}: is the 'eclipse-sumo' package complete? ({error})") from error
    return traci


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return int(probe.getsockname()[1])


def _connect(command: Sequence[str], name: str, workdir: Path, attempts: int = 3, timeout: float = 60.0):
    """Start SUMO as a TraCI server and connect to it: (process, connection, stderr path).

    A port another process took between the probe and SUMO's bind is retried on a new port."""
    traci = _traci()
    stderr_path = workdir / "sumo-traci.stderr"
    for _ in range(attempts):
        port = _free_port()
        with open(stderr_path, "w") as stderr:
            process = subprocess.Popen([*command, "--remote-port", str(port)], cwd=workdir, env=_environment(),
                                       stdout=subprocess.DEVNULL, stderr=stderr)  # fmt: skip
        deadline = time.monotonic() + timeout
        while process.poll() is None and time.monotonic() < deadline:
            try:  # numRetries=0: one silent try (traci's own retries print to stdout)
                return process, traci.connect(port, numRetries=0, proc=process), stderr_path
            except (traci.exceptions.FatalTraCIError, traci.exceptions.TraCIException):
                time.sleep(0.05)
        if process.poll() is None:
            process.kill()
            process.wait()
            raise SumoError(f"sumo (TraCI) for network {name!r} did not accept a connection within {timeout:.0f} s")
        output = stderr_path.read_text(errors="replace")
        if "port" not in output.lower() and "socket" not in output.lower():
            break
    raise SumoError(f"sumo (TraCI) failed on network {name!r} (exit status {process.returncode}):\n{_tail(output)}")


class _Script:
    """The episodes of one run: starts them and gives the commands that are due at each step."""

    def __init__(self, connection: Any, script: EpisodeScript, seed: int, time_step: float, motor: Collection[str]):
        self.connection, self.script, self.time_step = connection, script, time_step
        self.motor = frozenset(motor)
        self.rng = np.random.default_rng([seed, 5])
        self.errors = _traci().exceptions.TraCIException
        self.due: dict[int, list[tuple[str, float]]] = {}  # step -> (vehicle, speed to set; -1 hands back)
        self.free_from: dict[str, int] = {}  # vehicle -> first step it may start another episode
        self.episodes: list[Episode] = []
        self.probability = 1.0 - math.exp(-script.rate)  # per vehicle and whole second
        self.shares = np.asarray(script.shares, dtype=np.float64) / sum(script.shares)

    def steps(self, seconds: float) -> int:
        return max(1, int(math.ceil(seconds / self.time_step - 1e-9)))

    def before_step(self, step: int) -> None:
        """Commands given before SUMO computes ``step``, the row of the FCD at ``step * time_step``."""
        for vehicle, speed in self.due.pop(step, ()):
            try:
                self.connection.vehicle.setSpeed(vehicle, speed)
            except self.errors:  # the vehicle has arrived or was removed
                pass
        per_second = int(round(1.0 / self.time_step))
        if step * self.time_step + 1e-9 < self.script.begin or step % per_second:
            return
        vehicles = sorted(self.motor.intersection(self.connection.vehicle.getIDList()))
        draws = self.rng.random(len(vehicles))
        for vehicle, draw in zip(vehicles, draws):
            if draw < self.probability and self.free_from.get(vehicle, 0) <= step:
                kind = EPISODE_KINDS[int(self.rng.choice(len(EPISODE_KINDS), p=self.shares))]
                try:
                    episode = self._start(vehicle, kind, step)
                except self.errors:
                    episode = None
                if episode is not None:
                    self.episodes.append(episode)
                    self.free_from[vehicle] = episode.end + self.steps(self.script.cooldown)

    def _start(self, vehicle: str, kind: str, step: int) -> Episode | None:
        vehicle_domain, script = self.connection.vehicle, self.script
        speed = vehicle_domain.getSpeed(vehicle)
        if speed < script.min_speed:
            return None
        follower, gap = vehicle_domain.getFollower(vehicle, script.follower_distance)
        if not follower or not 0.0 <= gap <= script.follower_distance:  # nobody would have to react
            return None
        if vehicle_domain.getLaneID(follower) != vehicle_domain.getLaneID(vehicle):  # behind on another lane
            return None
        if kind == "lane_change":
            for direction in self.rng.permutation([1, -1]):
                if vehicle_domain.couldChangeLane(vehicle, int(direction)):
                    target = vehicle_domain.getLaneIndex(vehicle) + int(direction)
                    vehicle_domain.changeLane(vehicle, target, script.lane_change_time)
                    return Episode(vehicle, kind, step, step + self.steps(script.lane_change_time))
            kind = "brake"  # no free neighbouring lane
        if kind == "stop":
            target, deceleration, hold = 0.0, self.rng.uniform(*script.stop_deceleration), self.rng.uniform(*script.stop_hold)
        else:
            target = speed * self.rng.uniform(*script.brake_fraction)
            deceleration, hold = self.rng.uniform(*script.brake_deceleration), self.rng.uniform(*script.brake_hold)
        ramp = (speed - target) / deceleration  # seconds
        vehicle_domain.slowDown(vehicle, target, ramp)
        held = step + self.steps(ramp)
        end = held + self.steps(hold)
        self.due.setdefault(held, []).append((vehicle, target))  # keep the target speed...
        self.due.setdefault(end, []).append((vehicle, -1.0))  # ...then hand the vehicle back to SUMO
        return Episode(vehicle, kind, step, end)


def run_scripted(
    command: Sequence[str],
    duration: float,
    time_step: float,
    seed: int,
    motor: Collection[str],
    script: EpisodeScript,
    name: str,
    workdir: Path,
) -> list[Episode]:
    """Run the SUMO ``command`` (as ``run_sumo`` builds it, with its FCD output) through TraCI for
    ``duration`` seconds, scripting episodes on the vehicles whose ids are in ``motor``.

    Returns the episodes in the order they started. Raises ``SumoError`` naming the network when
    SUMO fails.
    """
    traci = _traci()
    process, connection, stderr_path = _connect(command, name, Path(workdir))
    episodes = _Script(connection, script, seed, time_step, motor)
    try:
        for step in range(int(round(duration / time_step))):
            episodes.before_step(step)
            connection.simulationStep()
    except traci.exceptions.FatalTraCIError as error:
        process.wait()
        output = stderr_path.read_text(errors="replace")
        raise SumoError(f"sumo (TraCI) failed on network {name!r} ({error}):\n{_tail(output)}") from error
    finally:
        try:
            connection.close()
        except (traci.exceptions.FatalTraCIError, OSError):
            pass
        if process.poll() is None:
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    if process.returncode != 0:
        output = stderr_path.read_text(errors="replace")
        raise SumoError(f"sumo (TraCI) failed on network {name!r} (exit status {process.returncode}):\n{_tail(output)}")
    return episodes.episodes
