"""Benchmark versions: what a SUMO window holds and how varied the traffic in it is.

``v1`` is the benchmark as it always was (2 s history + 3 s future, every driver of a vehicle type
with SUMO's default parameters), kept so that results stay comparable. ``v2`` is harder in the ways
real data is: every motor vehicle and bicycle gets its own driver, its car-following and
lane-changing parameters drawn from ``DriverSpread`` (so a model has to read a driver's style from
its history), bicycles and pedestrians depart twice as often, and the horizon is nuScenes' and
Argoverse 2's 6 s (2 s history + 6 s future).

A driver is a SUMO vType of its own, ``<base>.<n>`` (e.g. ``car.17``), written with the run's demand;
``base_type_id`` maps it back to the base type (``car``), whose size and agent type it keeps.

Units: metres, seconds, m/s^2.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np

DRIVER_SEPARATOR = "."


def base_type_id(type_id: str) -> str:
    """The base vType of a driver's vType (``car.17`` -> ``car``); other ids as they are."""
    return type_id.split(DRIVER_SEPARATOR, 1)[0]


@dataclasses.dataclass(frozen=True)
class DriverSpread:
    """Ranges (low, high) each driver's parameters are drawn from, uniformly unless said otherwise.

    Car following (Krauss, SUMO's default model): ``sigma`` driver imperfection (SUMO default 0.5),
    ``tau`` desired time headway (s, default 1), ``min_gap`` standstill gap (m, default 2.5),
    ``accel_scale`` / ``decel_scale`` multiply the vehicle class's acceleration / deceleration,
    ``speed_factor`` (normal: mean, standard deviation, clipped to ``speed_factor_range``) the share
    of the speed limit the driver aims for, fixed per driver; ``action_steps`` how many 0.1 s steps
    pass between a driver's decisions (reaction time; default 1). Lane changing (LC2013):
    ``lc_speed_gain`` eagerness to overtake (default 1), ``lc_cooperative`` willingness to make
    room (default 1), ``lc_assertive`` acceptance of small gaps (default 1), ``lc_keep_right``
    (default 1). Bicycles draw ``sigma``, ``speed_factor`` and ``action_steps`` only.
    """

    sigma: tuple[float, float] = (0.05, 0.8)
    tau: tuple[float, float] = (0.6, 2.0)
    min_gap: tuple[float, float] = (1.0, 4.0)
    accel_scale: tuple[float, float] = (0.6, 1.4)
    decel_scale: tuple[float, float] = (0.7, 1.2)
    speed_factor: tuple[float, float] = (1.0, 0.15)
    speed_factor_range: tuple[float, float] = (0.7, 1.4)
    action_steps: tuple[int, int] = (1, 5)
    lc_speed_gain: tuple[float, float] = (0.2, 5.0)
    lc_cooperative: tuple[float, float] = (0.3, 1.0)
    lc_assertive: tuple[float, float] = (0.8, 3.0)
    lc_keep_right: tuple[float, float] = (0.2, 3.0)


# SUMO's default acceleration and deceleration per vClass (m/s^2; "Vehicle Type Parameter Defaults")
DEFAULT_ACCEL_DECEL: dict[str, tuple[float, float]] = {
    "passenger": (2.6, 4.5),
    "delivery": (2.6, 4.5),
    "truck": (1.3, 4.0),
    "bus": (1.2, 4.0),
    "motorcycle": (6.0, 10.0),
    "bicycle": (1.2, 3.0),
}


def draw_driver(spread: DriverSpread, vclass: str, rng: np.random.Generator, time_step: float) -> dict[str, str]:
    """The vType attributes of one driver of ``vclass`` (strings, as SUMO reads them)."""
    mean, deviation = spread.speed_factor
    low, high = spread.speed_factor_range
    action = int(rng.integers(spread.action_steps[0], spread.action_steps[1] + 1))
    attributes = {
        "sigma": f"{rng.uniform(*spread.sigma):.3f}",
        "speedFactor": f"{np.clip(rng.normal(mean, deviation), low, high):.3f}",
        "speedDev": "0",  # the driver's own factor, not a new draw per trip
        "actionStepLength": f"{action * time_step:.1f}",
    }
    if vclass == "bicycle":
        return attributes
    accel, decel = DEFAULT_ACCEL_DECEL.get(vclass, DEFAULT_ACCEL_DECEL["passenger"])
    decel = decel * rng.uniform(*spread.decel_scale)
    attributes.update({
        "tau": f"{rng.uniform(*spread.tau):.3f}",
        "minGap": f"{rng.uniform(*spread.min_gap):.3f}",
        "accel": f"{accel * rng.uniform(*spread.accel_scale):.3f}",
        "decel": f"{decel:.3f}",
        "emergencyDecel": f"{max(9.0, decel):.3f}",
        "lcSpeedGain": f"{rng.uniform(*spread.lc_speed_gain):.3f}",
        "lcCooperative": f"{rng.uniform(*spread.lc_cooperative):.3f}",
        "lcAssertive": f"{rng.uniform(*spread.lc_assertive):.3f}",
        "lcKeepRight": f"{rng.uniform(*spread.lc_keep_right):.3f}",
    })  # fmt: skip
    return attributes


def assign_drivers(trips: Path, spread: DriverSpread, classes: dict[str, str], sizes: dict[str, tuple[float, float]],
                   rng: np.random.Generator, time_step: float) -> list[str]:  # fmt: skip
    """Give every trip of ``trips`` a driver of its own (rewrites the file in place) and return the
    ``<vType .../>`` lines that define them. ``classes``: base vType id -> vClass; ``sizes``: base
    vType id -> (length, width) in metres."""
    tree = ElementTree.parse(trips)
    lines = []
    for number, element in enumerate(tree.getroot().findall("trip")):
        base = element.get("type", "")
        if base not in classes:
            raise ValueError(f"{trips}: trip {element.get('id')!r} has the type {base!r}, not one of {sorted(classes)}")
        driver = f"{base}{DRIVER_SEPARATOR}{number}"
        element.set("type", driver)
        length, width = sizes[base]
        attributes = {"id": driver, "vClass": classes[base], "length": f"{length:g}", "width": f"{width:g}",
                      **draw_driver(spread, classes[base], rng, time_step)}  # fmt: skip
        lines.append("    <vType " + " ".join(f'{key}="{value}"' for key, value in attributes.items()) + "/>")
    tree.write(trips)
    return lines


@dataclasses.dataclass(frozen=True)
class BenchmarkVersion:
    """What the windows of one version of the benchmark hold.

    ``drivers``: the spread of per-driver parameters (None: SUMO's defaults for every driver of a
    type); ``bicycle_rate``, ``pedestrian_rate``: departures per second relative to ``v1``'s (a
    network without bicycles or pedestrians gets none either way).
    """

    name: str
    history_steps: int
    future_steps: int
    drivers: DriverSpread | None = None
    bicycle_rate: float = 1.0
    pedestrian_rate: float = 1.0
    description: str = ""

    @property
    def window_steps(self) -> int:
        return self.history_steps + self.future_steps


V1 = BenchmarkVersion("v1", 20, 30, description="2 s history + 3 s future; SUMO's default driver of each vehicle type")
V2 = BenchmarkVersion(
    "v2", 20, 60, drivers=DriverSpread(), bicycle_rate=2.0, pedestrian_rate=2.0,
    description="2 s history + 6 s future; a driver of its own per motor vehicle and bicycle; twice the bicycles and pedestrians",
)  # fmt: skip
VERSIONS: dict[str, BenchmarkVersion] = {version.name: version for version in (V1, V2)}


def benchmark_version(name: str | BenchmarkVersion) -> BenchmarkVersion:
    """The version called ``name`` (a ``BenchmarkVersion`` as it is); a clear error for an unknown one."""
    if isinstance(name, BenchmarkVersion):
        return name
    if name not in VERSIONS:
        raise ValueError(f"unknown SUMO benchmark version {name!r}; expected one of {', '.join(VERSIONS)}")
    return VERSIONS[name]
