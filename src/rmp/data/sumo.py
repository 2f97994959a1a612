"""The embedded SUMO benchmark: simulated traffic cut into scenario windows.

Each *simulation run* (one work item of the cache writer) builds or picks a road network,
draws random demand for it (cars and other motor vehicles, plus bicycles and pedestrians where
the network has room for them), runs SUMO at 10 Hz with floating-car-data output and cuts the
recorded tracks into windows of 2 s history + 3 s future around randomly chosen ego vehicles::

    NetworkSpec + seed --netgenerate / shipped net--> net.net.xml --randomTrips--> trips
        --sumo--> fcd.parquet --read_fcd--> Tracks --cut_windows--> Scenario, Scenario, ...

Everything runs offline with the binaries of the ``eclipse-sumo`` package (``sumo.SUMO_HOME``).
Splits come from disjoint simulation seeds, so no window is shared between train, val and test,
and the same seed gives the same data.

Units: metres, seconds, radians (counter-clockwise from +x) unless a name says otherwise; SUMO's
own angles are navigational degrees (0 = north, clockwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gzip
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import IO, Iterator, Sequence

import numpy as np

from rmp.data.cache import CacheConfig, CacheSummary, Skip, count_argument, work_folder, write_cache
from rmp.scenario import HEADING, LENGTH, NUM_FEATURES, VX, VY, WIDTH, X, Y, AgentType, PolylineType, Scenario

SOURCE = "sumo"
TIME_STEP = 0.1  # seconds between recorded steps (SUMO --step-length)
HISTORY_STEPS = 20  # 2 s observed
FUTURE_STEPS = 30  # 3 s to predict
WINDOW_STEPS = HISTORY_STEPS + FUTURE_STEPS
SPLITS: tuple[str, ...] = ("train", "val", "test")

# SUMO's default vehicle type sizes per vClass, (length, width) in metres ("Vehicle Type Parameter
# Defaults" in the SUMO documentation). The vType file we write states them explicitly, so the
# sizes in the scenarios are exactly the ones SUMO simulated, whatever its version's defaults.
SUMO_DEFAULT_SIZES: dict[str, tuple[float, float]] = {
    "passenger": (5.0, 1.8),
    "delivery": (6.5, 2.16),
    "truck": (7.1, 2.4),
    "bus": (12.0, 2.5),
    "motorcycle": (2.2, 0.9),
    "bicycle": (1.6, 0.65),
    "pedestrian": (0.215, 0.478),
}

VCLASS_AGENT_TYPE: dict[str, AgentType] = {
    "passenger": AgentType.VEHICLE,
    "delivery": AgentType.VEHICLE,
    "truck": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "motorcycle": AgentType.VEHICLE,
    "bicycle": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
}


@dataclasses.dataclass(frozen=True)
class VehicleType:
    """One SUMO vType we define: its id, vClass and size (metres)."""

    type_id: str
    vclass: str
    length: float
    width: float

    @property
    def agent_type(self) -> AgentType:
        return VCLASS_AGENT_TYPE.get(self.vclass, AgentType.OTHER)


def _vtype(type_id: str, vclass: str) -> VehicleType:
    length, width = SUMO_DEFAULT_SIZES[vclass]
    return VehicleType(type_id, vclass, length, width)


# Motor-vehicle mix: (vType, share of vehicle trips).
VEHICLE_MIX: tuple[tuple[VehicleType, float], ...] = (
    (_vtype("car", "passenger"), 0.86),
    (_vtype("van", "delivery"), 0.08),
    (_vtype("truck", "truck"), 0.04),
    (_vtype("bus", "bus"), 0.02),
)
BICYCLE_TYPE = _vtype("bike", "bicycle")
PEDESTRIAN_TYPE = _vtype("ped", "pedestrian")
VEHICLE_TYPES: dict[str, VehicleType] = {
    vtype.type_id: vtype for vtype in [v for v, _ in VEHICLE_MIX] + [BICYCLE_TYPE, PEDESTRIAN_TYPE]
}
# SUMO's own default types, for ids that are in no route file we wrote.
FALLBACK_TYPE = VehicleType("DEFAULT_VEHTYPE", "passenger", *SUMO_DEFAULT_SIZES["passenger"])

DEFAULT_LANE_WIDTH = 3.2  # metres, SUMO's default


class SumoError(RuntimeError):
    """A SUMO tool (netgenerate, randomTrips, sumo) failed; the message carries its stderr tail."""


class NetworkError(ValueError):
    """A road network that cannot be used (unreadable, or without any lane)."""


# ----------------------------------------------------------------------------- specs and plan


@dataclasses.dataclass(frozen=True)
class NetworkSpec:
    """A road network and the demand put on it.

    ``generator`` is ``"grid"``, ``"spider"`` or ``"rand"`` for a network built by netgenerate (its
    size drawn from the run's seed), or ``""`` for a network file shipped with SUMO at ``path``
    (relative to ``SUMO_HOME``). Periods are seconds between departures (randomTrips ``--period``);
    ``None`` means none of that kind.
    """

    name: str
    generator: str = ""
    path: str = ""
    vehicle_period: float = 1.0
    bicycle_period: float | None = None
    pedestrian_period: float | None = None
    fringe_factor: float = 1.0  # > 1 makes vehicle trips start and end at the network's border
    min_trip_distance: float = 100.0  # metres between a vehicle trip's start and end

    @property
    def pedestrians(self) -> bool:
        return self.pedestrian_period is not None

    @property
    def bicycles(self) -> bool:
        return self.bicycle_period is not None


# Generated networks with sidewalks and crossings, and real-world networks shipped with SUMO:
# Braunschweig (OSM import of the city centre), an Autobahn junction (A10, OSM) and the RiLSA
# example junction.
NETWORKS: tuple[NetworkSpec, ...] = (
    NetworkSpec("grid", "grid", vehicle_period=0.9, bicycle_period=6.0, pedestrian_period=2.5, fringe_factor=3.0),
    NetworkSpec("spider", "spider", vehicle_period=0.9, bicycle_period=6.0, pedestrian_period=2.5, fringe_factor=3.0),
    NetworkSpec("rand", "rand", vehicle_period=0.9, bicycle_period=6.0, pedestrian_period=2.5),
    NetworkSpec(
        "braunschweig", path="tools/game/bs3d/bs.net.xml",
        vehicle_period=0.6, bicycle_period=4.0, pedestrian_period=2.0, min_trip_distance=300.0,
    ),
    NetworkSpec("a10", path="tools/game/A10KW/osm.net.xml", vehicle_period=0.5, fringe_factor=10.0, min_trip_distance=500.0),
    NetworkSpec(
        "rilsa", path="tools/sumolib/scenario/scenarios/RealWorld/RiLSA_example1/net.net.xml",
        vehicle_period=0.8, bicycle_period=8.0, fringe_factor=10.0,
    ),
)


@dataclasses.dataclass(frozen=True)
class SimulationRun:
    """One simulation: a network, a seed and how many windows to cut from it (one work item)."""

    split: str
    index: int
    network: NetworkSpec
    seed: int
    duration: float  # seconds simulated, warm-up included
    windows: int  # windows to cut (fewer when the traffic offers fewer)
    warmup: float = 60.0  # seconds before the first window, while the network fills
    stride: float = 1.0  # seconds between window starts
    agent_radius: float = 60.0  # metres around the ego at the last history step
    focal_radius: float = 30.0  # metres around the ego where the focal is looked for
    map_radius: float = 80.0  # metres: half the side of the map box around the ego

    @property
    def name(self) -> str:
        return f"{self.split}-{self.network.name}-{self.seed}"


SPLIT_CODES: dict[str, int] = {split: code for code, split in enumerate(SPLITS)}
RUNS_PER_SPLIT_LIMIT = 100_000
EGOS_PER_START = 5  # windows planned per start time when sizing a run's duration


def run_seed(seed: int, split: str, index: int) -> int:
    """The simulation seed of run ``index`` of ``split``: distinct across splits and runs."""
    if split not in SPLIT_CODES:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if not 0 <= index < RUNS_PER_SPLIT_LIMIT:
        raise ValueError(f"run index {index} outside [0, {RUNS_PER_SPLIT_LIMIT})")
    value = (seed * len(SPLITS) + SPLIT_CODES[split]) * RUNS_PER_SPLIT_LIMIT + index
    if not 0 <= value < 2**31:  # SUMO and netgenerate take 32-bit seeds
        raise ValueError(f"seed {seed} too large: use 0 <= seed < {2**31 // (len(SPLITS) * RUNS_PER_SPLIT_LIMIT)}")
    return value


def plan_runs(
    split: str,
    windows: int,
    seed: int = 0,
    networks: Sequence[NetworkSpec] = NETWORKS,
    windows_per_run: int = 1000,
    warmup: float = 60.0,
    stride: float = 1.0,
    min_span: float = 60.0,
) -> list[SimulationRun]:
    """Split ``windows`` of one split over simulation runs, cycling through ``networks``.

    Every network gets at least one run; a run's duration (seconds) covers the warm-up, then
    enough start times for its quota at ``EGOS_PER_START`` windows each (at least ``min_span``
    seconds, or one start per window when the quota is smaller).
    """
    if windows <= 0:
        return []
    if not networks:
        raise ValueError("no networks to simulate")
    count = max(len(networks), math.ceil(windows / windows_per_run))
    base, extra = divmod(windows, count)
    runs = []
    for index in range(count):
        quota = base + (1 if index < extra else 0)
        if quota == 0:
            continue
        # at least one start time per window up to min_span, for variety in small runs
        span = max(min(min_span, quota * stride), math.ceil(quota / EGOS_PER_START) * stride)
        duration = warmup + span + WINDOW_STEPS * TIME_STEP
        network = networks[index % len(networks)]
        runs.append(SimulationRun(split, index, network, run_seed(seed, split, index), float(duration), quota, warmup, stride))
    return runs


# ----------------------------------------------------------------------------- SUMO tools


def sumo_home() -> Path:
    """SUMO_HOME of the installed ``eclipse-sumo`` package."""
    try:
        import sumo
    except ImportError as error:  # pragma: no cover - a dependency of the package
        raise SumoError("the 'eclipse-sumo' package is not installed (pip install eclipse-sumo)") from error
    return Path(sumo.SUMO_HOME)


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    return env


def _tail(text: str, characters: int = 2000) -> str:
    text = text.strip()
    return text if len(text) <= characters else "..." + text[-characters:]


def _call(command: list[str], what: str, network: str, cwd: Path) -> None:
    """Run one SUMO tool; raise ``SumoError`` with its stderr tail when it fails."""
    try:
        done = subprocess.run(command, cwd=cwd, env=_environment(), capture_output=True, text=True, errors="replace")
    except OSError as error:
        raise SumoError(f"{what} for network {network!r} could not start ({command[0]}): {error}") from error
    if done.returncode != 0:
        output = done.stderr or done.stdout
        raise SumoError(f"{what} failed on network {network!r} (exit status {done.returncode}):\n{_tail(output)}")


def _binary(name: str) -> str:
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoError(f"{path} not found: is the 'eclipse-sumo' package complete?")
    return str(path)


def _netgenerate_arguments(generator: str, rng: np.random.Generator) -> list[str]:
    """Network-type arguments of netgenerate, with sizes drawn from ``rng`` (metres)."""
    lanes = str(int(rng.integers(1, 3)))
    if generator == "grid":
        count = int(rng.integers(3, 6))
        length = float(rng.uniform(100.0, 200.0))
        return ["--grid", "--grid.number", str(count), "--grid.length", f"{length:.1f}", "--default.lanenumber", lanes]
    if generator == "spider":
        arms = int(rng.integers(4, 8))
        circles = int(rng.integers(2, 5))
        radius = float(rng.uniform(70.0, 130.0))
        return [
            "--spider", "--spider.arm-number", str(arms), "--spider.circle-number", str(circles),
            "--spider.space-radius", f"{radius:.1f}", "--default.lanenumber", lanes,
        ]  # fmt: skip
    if generator == "rand":
        iterations = int(rng.integers(40, 90))
        return [
            "--rand", "--rand.iterations", str(iterations), "--rand.min-distance", "80",
            "--rand.max-distance", "220", "--rand.min-angle", "45", "--default.lanenumber", lanes,
        ]  # fmt: skip
    raise ValueError(f"unknown network generator {generator!r}; expected 'grid', 'spider' or 'rand'")


def build_network(spec: NetworkSpec, seed: int, workdir: Path) -> Path:
    """The network file of one run: generated into ``workdir`` or the shipped file itself."""
    if not spec.generator:
        path = sumo_home() / spec.path
        if not spec.path or not path.is_file():
            raise NetworkError(f"network {spec.name!r}: file {path} not found in this SUMO installation")
        return path
    rng = np.random.default_rng([seed, 1])
    output = workdir / f"{spec.name}.net.xml"
    command = [_binary("netgenerate"), *_netgenerate_arguments(spec.generator, rng), "--seed", str(seed)]
    command += ["--tls.guess", "--no-turnarounds", "--sidewalks.guess", "--crossings.guess", "-o", str(output)]
    _call(command, "netgenerate", spec.name, workdir)
    return output


def _random_trips(network: Path, output: Path, seed: int, end: float, period: float, prefix: str,
                  type_id: str, extra: list[str], name: str, workdir: Path) -> None:  # fmt: skip
    script = sumo_home() / "tools" / "randomTrips.py"
    command = [sys.executable, str(script), "-n", str(network), "-o", str(output), "--seed", str(seed)]
    command += ["--begin", "0", "--end", f"{end:.1f}", "--period", f"{period:g}", "--prefix", prefix]
    command += ["--trip-attributes", f'type="{type_id}"', *extra]
    _call(command, f"randomTrips ({prefix})", name, workdir)


def write_vtypes(path: Path) -> None:
    """Write the vType definitions (explicit length and width, metres) as a SUMO additional file."""
    lines = ["<additional>"]
    for vtype in VEHICLE_TYPES.values():
        lines.append(f'    <vType id="{vtype.type_id}" vClass="{vtype.vclass}" length="{vtype.length}" width="{vtype.width}"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")


def _assign_vehicle_types(trips: Path, rng: np.random.Generator) -> None:
    """Give each vehicle trip a type drawn from ``VEHICLE_MIX`` (rewrites ``trips`` in place)."""
    tree = ElementTree.parse(trips)
    elements = tree.getroot().findall("trip")
    shares = np.array([share for _, share in VEHICLE_MIX])
    choice = rng.choice(len(VEHICLE_MIX), size=len(elements), p=shares / shares.sum())
    for element, kind in zip(elements, choice):
        element.set("type", VEHICLE_MIX[int(kind)][0].type_id)
    tree.write(trips)


def read_route_types(paths: Sequence[Path]) -> dict[str, str]:
    """Agent id -> vType id for every vehicle, trip and person in route / trip files."""
    types: dict[str, str] = {}
    for path in paths:
        for _, element in ElementTree.iterparse(path, events=("end",)):
            if element.tag in ("trip", "vehicle", "flow", "person"):
                types[element.get("id", "")] = element.get("type", FALLBACK_TYPE.type_id)
                element.clear()
    return types


def sub_seed(seed: int, purpose: int) -> int:
    """An independent 31-bit seed for one purpose (one trip file...) of the run with ``seed``."""
    return int(np.random.SeedSequence([seed, purpose]).generate_state(1)[0] >> 1)


def make_demand(spec: NetworkSpec, network: Path, seed: int, duration: float, workdir: Path) -> tuple[list[Path], dict[str, str]]:
    """Random trips for vehicles (and bicycles, pedestrians where ``spec`` asks for them).

    Returns the trip files (in loading order) and agent id -> vType id.
    """
    files = []
    vehicles = workdir / "vehicles.trips.xml"
    extra = ["--fringe-factor", f"{spec.fringe_factor:g}", "--min-distance", f"{spec.min_trip_distance:g}", "--vclass", "passenger"]
    _random_trips(network, vehicles, sub_seed(seed, 10), duration, spec.vehicle_period, "veh", "car", extra, spec.name, workdir)
    _assign_vehicle_types(vehicles, np.random.default_rng([seed, 2]))
    files.append(vehicles)
    if spec.bicycle_period is not None:
        bicycles = workdir / "bicycles.trips.xml"
        extra = ["--vclass", "bicycle", "--min-distance", "100"]
        period = spec.bicycle_period
        _random_trips(network, bicycles, sub_seed(seed, 11), duration, period, "bike", BICYCLE_TYPE.type_id, extra, spec.name, workdir)
        files.append(bicycles)
    if spec.pedestrian_period is not None:
        pedestrians = workdir / "pedestrians.trips.xml"
        extra = ["--pedestrians", "--min-distance", "50", "--max-distance", "600"]
        period, type_id = spec.pedestrian_period, PEDESTRIAN_TYPE.type_id
        _random_trips(network, pedestrians, sub_seed(seed, 12), duration, period, "ped", type_id, extra, spec.name, workdir)
        files.append(pedestrians)
    types = read_route_types(files)
    if not types:
        raise NetworkError(f"network {spec.name!r}: randomTrips produced no trips (no usable edges?)")
    return files, types


def run_sumo(
    network: Path,
    routes: Sequence[Path],
    additional: Sequence[Path],
    output: Path,
    duration: float,
    seed: int,
    name: str,
    extra_options: Sequence[str] = (),
) -> Path:
    """Simulate ``duration`` seconds at ``TIME_STEP`` and write FCD (x, y, angle, speed) as parquet.

    Raises ``SumoError`` with SUMO's stderr tail and the network ``name`` when SUMO fails.
    """
    command = [_binary("sumo"), "-n", str(network), "--begin", "0", "--end", f"{duration:.1f}"]
    if routes:
        command += ["-r", ",".join(str(path) for path in routes)]
    if additional:
        command += ["-a", ",".join(str(path) for path in additional)]
    command += [
        "--step-length", f"{TIME_STEP:g}", "--seed", str(seed),
        "--fcd-output", str(output), "--fcd-output.attributes", "x,y,angle,speed", "--output.column-header", "plain",
        "--ignore-route-errors", "--time-to-teleport.remove", "--collision.action", "remove",
        "--lanechange.duration", "2",  # continuous lane changes instead of 3 m jumps in one step
        "--no-step-log", "--no-warnings", "--duration-log.disable",
        *extra_options,
    ]  # fmt: skip
    _call(command, "sumo", name, output.parent)
    if not output.exists():
        raise SumoError(f"sumo wrote no FCD output for network {name!r} ({output})")
    return output


# ----------------------------------------------------------------------------- FCD -> tracks


def fcd_to_states(
    x: np.ndarray, y: np.ndarray, angle: np.ndarray, speed: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """SUMO FCD rows -> grid states [R, F] in ``FEATURES`` order (float64).

    ``x``, ``y``: front-bumper centre (metres); ``angle``: navigational degrees (0 = north,
    clockwise); ``speed``: m/s along the heading; ``length``, ``width``: metres (scalars broadcast).
    Heading = radians(90 - angle), wrapped to [-pi, pi); box centre = front - length / 2 along it.
    """
    x, y, angle, speed = (np.asarray(value, dtype=np.float64) for value in (x, y, angle, speed))
    heading = np.radians(90.0 - angle)
    heading = (heading + np.pi) % (2.0 * np.pi) - np.pi
    cos, sin = np.cos(heading), np.sin(heading)
    half = 0.5 * np.asarray(length, dtype=np.float64)
    states = np.empty(x.shape + (NUM_FEATURES,), dtype=np.float64)
    states[..., X] = x - half * cos
    states[..., Y] = y - half * sin
    states[..., HEADING] = heading
    states[..., VX] = speed * cos
    states[..., VY] = speed * sin
    states[..., LENGTH] = length
    states[..., WIDTH] = width
    return states


@dataclasses.dataclass
class Tracks:
    """All recorded tracks of one run, each contiguous in time.

    Track ``k`` covers steps ``first[k]..last[k]`` (inclusive, steps of ``TIME_STEP`` from time 0);
    its states are ``states[offset[k] : offset[k] + last[k] - first[k] + 1]``.
    """

    ids: np.ndarray  # [K] str
    agent_type: np.ndarray  # [K] int8, AgentType
    first: np.ndarray  # [K] int64
    last: np.ndarray  # [K] int64
    offset: np.ndarray  # [K] int64
    states: np.ndarray  # [R, F] float32

    def __len__(self) -> int:
        return int(len(self.ids))

    def rows(self, tracks: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row index and validity for tracks [N] x steps [T] -> ([N, T], [N, T])."""
        first, last = self.first[tracks][:, None], self.last[tracks][:, None]
        valid = (steps[None, :] >= first) & (steps[None, :] <= last)
        rows = self.offset[tracks][:, None] + np.clip(steps[None, :] - first, 0, last - first)
        return rows, valid


def _jump_limit(speed: np.ndarray) -> np.ndarray:
    """Largest plausible displacement (metres) in one step at ``speed`` (m/s)."""
    return 3.0 + 2.0 * speed * TIME_STEP


def tracks_from_rows(
    ids: np.ndarray,
    steps: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    angle: np.ndarray,
    speed: np.ndarray,
    types: dict[str, str],
) -> Tracks:
    """FCD rows (any order) -> contiguous ``Tracks``.

    A track is cut where its id skips a step or jumps farther than ``_jump_limit`` (a teleport or
    re-insertion); the pieces after a cut get ids ``<id>#1``, ``<id>#2``...
    """
    ids = np.asarray(ids).astype(str)
    unique, codes = np.unique(ids, return_inverse=True)
    order = np.lexsort((steps, codes))
    codes, steps = codes[order], np.asarray(steps, np.int64)[order]
    x, y, angle, speed = (np.asarray(v, np.float64)[order] for v in (x, y, angle, speed))
    vtypes = [VEHICLE_TYPES.get(types.get(agent, ""), FALLBACK_TYPE) for agent in unique]
    length = np.array([v.length for v in vtypes])[codes]
    width = np.array([v.width for v in vtypes])[codes]
    states = fcd_to_states(x, y, angle, speed, length, width)

    count = len(codes)
    start = np.ones(count, dtype=bool)
    if count > 1:
        same = codes[1:] == codes[:-1]
        jump = np.hypot(np.diff(states[:, X]), np.diff(states[:, Y])) > _jump_limit(np.maximum(speed[1:], speed[:-1]))
        start[1:] = ~same | (np.diff(steps) != 1) | jump
    offset = np.flatnonzero(start)
    end = np.append(offset[1:], count) - 1
    track_code = codes[offset]
    # piece number within the same SUMO id: position minus the position of the id's first piece
    first_piece = np.flatnonzero(np.append(True, track_code[1:] != track_code[:-1]))
    piece = np.arange(len(offset)) - np.repeat(first_piece, np.diff(np.append(first_piece, len(offset))))
    names = [unique[c] if p == 0 else f"{unique[c]}#{p}" for c, p in zip(track_code, piece)]
    agent_type = np.array([int(vtypes[c].agent_type) for c in track_code], dtype=np.int8)
    return Tracks(
        ids=np.array(names, dtype=str),
        agent_type=agent_type,
        first=steps[offset],
        last=steps[end],
        offset=offset.astype(np.int64),
        states=states.astype(np.float32),
    )


def read_fcd(path: Path, types: dict[str, str]) -> Tracks:
    """Read SUMO's parquet FCD output (columns time, id, x, y, angle, speed) into ``Tracks``."""
    import pyarrow.parquet as parquet

    table = parquet.read_table(path, columns=["time", "id", "x", "y", "angle", "speed"])
    if table.num_rows == 0:
        raise NetworkError(f"{path}: the simulation recorded no agent (empty FCD)")
    column = {name: table.column(name).to_numpy() for name in ("time", "x", "y", "angle", "speed")}
    ids = table.column("id").to_numpy(zero_copy_only=False)
    steps = np.rint(column["time"] / TIME_STEP).astype(np.int64)
    return tracks_from_rows(ids, steps, column["x"], column["y"], column["angle"], column["speed"], types)


# ----------------------------------------------------------------------------- road map


def _clean(points: np.ndarray) -> np.ndarray:
    """Drop consecutive duplicate points of a [P, 2] polyline."""
    if len(points) < 2:
        return points
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6
    return points[keep]


def offset_polyline(points: np.ndarray, distance: float) -> np.ndarray:
    """Shift a [P, 2] polyline sideways by ``distance`` metres (positive = to the left)."""
    points = _clean(np.asarray(points, dtype=np.float64))
    if len(points) < 2:
        return points.copy()
    tangent = np.empty_like(points)
    tangent[1:-1] = points[2:] - points[:-2]
    tangent[0] = points[1] - points[0]
    tangent[-1] = points[-1] - points[-2]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return points + distance * left


def _parse_shape(text: str | None) -> np.ndarray:
    if not text:
        return np.zeros((0, 2))
    values = [pair.split(",")[:2] for pair in text.split()]
    return np.asarray(values, dtype=np.float64).reshape(-1, 2)


def _open(path: Path) -> IO[bytes]:
    return gzip.open(path, "rb") if str(path).endswith(".gz") else open(path, "rb")


@dataclasses.dataclass
class RoadMap:
    """A network's map polylines, with a flat segment table for fast box queries.

    ``lines[i]`` is a [P_i, 2] polyline (metres, network frame) of type ``types[i]``; segment ``j``
    runs from ``lines[line[j]][point[j]]`` to the next point and has bounding box ``boxes[j]``
    (xmin, ymin, xmax, ymax).
    """

    name: str
    lines: list[np.ndarray]
    types: np.ndarray  # [L] int8, PolylineType
    line: np.ndarray  # [K] int64
    point: np.ndarray  # [K] int64
    boxes: np.ndarray  # [K, 4] float64

    @classmethod
    def from_polylines(cls, name: str, lines: list[np.ndarray], types: list[int]) -> "RoadMap":
        kept = [(line, kind) for line, kind in zip(lines, types) if len(line) >= 2]
        lines = [line for line, _ in kept]
        counts = np.array([len(line) - 1 for line in lines], dtype=np.int64)
        if not lines:
            return cls(name, [], np.zeros(0, np.int8), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)))
        start = np.concatenate([line[:-1] for line in lines])
        end = np.concatenate([line[1:] for line in lines])
        boxes = np.concatenate([np.minimum(start, end), np.maximum(start, end)], axis=1)
        line_index = np.repeat(np.arange(len(lines)), counts)
        point = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        return cls(name, lines, np.array([kind for _, kind in kept], np.int8), line_index, point, boxes)

    def query(self, center: np.ndarray, half_size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pieces of polylines inside the square ``center +- half_size`` (metres).

        Returns ``map_points`` [S, P, 2] float32 (padded with zeros), ``map_valid`` [S, P], ``map_type`` [S].
        """
        cx, cy = float(center[0]), float(center[1])
        inside = (
            (self.boxes[:, 0] <= cx + half_size) & (self.boxes[:, 2] >= cx - half_size)
            & (self.boxes[:, 1] <= cy + half_size) & (self.boxes[:, 3] >= cy - half_size)
        )  # fmt: skip
        kept = np.flatnonzero(inside)
        if len(kept) == 0:
            return np.zeros((0, 2, 2), np.float32), np.zeros((0, 2), bool), np.zeros(0, np.int8)
        line, point = self.line[kept], self.point[kept]
        new_run = np.ones(len(kept), dtype=bool)
        new_run[1:] = (line[1:] != line[:-1]) | (point[1:] != point[:-1] + 1)
        starts = np.flatnonzero(new_run)
        ends = np.append(starts[1:], len(kept)) - 1
        pieces = [self.lines[line[s]][point[s] : point[e] + 2] for s, e in zip(starts, ends)]
        width = max(len(piece) for piece in pieces)
        map_points = np.zeros((len(pieces), width, 2), np.float32)
        map_valid = np.zeros((len(pieces), width), bool)
        for i, piece in enumerate(pieces):
            map_points[i, : len(piece)] = piece
            map_valid[i, : len(piece)] = True
        return map_points, map_valid, self.types[line[starts]].copy()


def read_network(path: Path, name: str = "") -> RoadMap:
    """Parse a SUMO ``.net.xml`` (or ``.net.xml.gz``) into map polylines.

    Per normal edge (lanes by index, 0 = rightmost): each lane's centreline (LANE_CENTERLINE), the
    right side of lane 0 (ROAD_EDGE) and the left side of every lane (LANE_BOUNDARY), each lane
    side at +-width/2 of its centreline. Junction-internal lanes give centrelines only; crossings
    give their outline (CROSSWALK); walking areas are left out. Raises ``NetworkError`` for a file
    that cannot be parsed or has no lane.
    """
    name = name or Path(path).name
    lines: list[np.ndarray] = []
    types: list[int] = []
    lane_count = 0
    try:
        with _open(Path(path)) as handle:
            for _, element in ElementTree.iterparse(handle, events=("end",)):
                if element.tag != "edge":
                    continue
                function = element.get("function", "normal")
                lanes = sorted(element.findall("lane"), key=lambda lane: int(lane.get("index", "0")))
                lane_count += len(lanes)
                for lane in lanes:
                    centre = _clean(_parse_shape(lane.get("shape")))
                    if len(centre) < 2:
                        continue
                    half = 0.5 * float(lane.get("width", DEFAULT_LANE_WIDTH))
                    if function == "crossing":
                        left, right = offset_polyline(centre, half), offset_polyline(centre, -half)
                        lines.append(np.concatenate([left, right[::-1], left[:1]]))
                        types.append(int(PolylineType.CROSSWALK))
                    elif function == "walkingarea":
                        continue
                    elif function == "internal":
                        lines.append(centre)
                        types.append(int(PolylineType.LANE_CENTERLINE))
                    else:
                        lines.append(centre)
                        types.append(int(PolylineType.LANE_CENTERLINE))
                        if lane is lanes[0]:
                            lines.append(offset_polyline(centre, -half))
                            types.append(int(PolylineType.ROAD_EDGE))
                        lines.append(offset_polyline(centre, half))
                        types.append(int(PolylineType.LANE_BOUNDARY))
                element.clear()
    except (ElementTree.ParseError, OSError, ValueError) as error:
        raise NetworkError(f"network {name!r}: cannot read {path}: {error}") from error
    if lane_count == 0 or not lines:
        raise NetworkError(f"network {name!r}: {path} has no lanes (empty network)")
    return RoadMap.from_polylines(name, lines, types)


# ----------------------------------------------------------------------------- windows


@dataclasses.dataclass
class Simulation:
    """What one run recorded: its tracks and its road map."""

    run: SimulationRun
    tracks: Tracks
    road: RoadMap


def simulate(run: SimulationRun, workdir: Path | None = None, scratch: str | os.PathLike | None = None) -> Simulation:
    """Build the network, draw demand, run SUMO and read the tracks of ``run``.

    Temporary files go to ``workdir``, else to a temporary folder made in ``scratch`` (default: the
    system's temporary folder) and removed afterwards.
    """
    if workdir is None:
        if scratch is not None:
            Path(scratch).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="rmp-sumo-", dir=scratch) as folder:
            return simulate(run, Path(folder))
    # the tools run with ``workdir`` as their working folder, so a relative path would be read from
    # inside it (``rmp data sumo data/sumo`` wrote to data/sumo/.work/.../data/sumo/.work/...)
    workdir = Path(workdir).absolute()
    network = build_network(run.network, run.seed, workdir)
    road = read_network(network, run.network.name)
    vtypes = workdir / "vtypes.add.xml"
    write_vtypes(vtypes)
    routes, types = make_demand(run.network, network, run.seed, run.duration, workdir)
    fcd = run_sumo(network, routes, [vtypes], workdir / "fcd.parquet", run.duration, run.seed, run.network.name)
    return Simulation(run, read_fcd(fcd, types), road)


def window_candidates(tracks: Tracks, starts: np.ndarray) -> np.ndarray:
    """All (start step, ego track) pairs [M, 2] where a vehicle track covers the whole window."""
    vehicles = np.flatnonzero(tracks.agent_type == int(AgentType.VEHICLE))
    if len(vehicles) == 0 or len(starts) == 0:
        return np.zeros((0, 2), np.int64)
    covers = (tracks.first[vehicles][None, :] <= starts[:, None]) & (
        tracks.last[vehicles][None, :] >= starts[:, None] + WINDOW_STEPS - 1
    )  # [starts, vehicles]
    start_index, vehicle_index = np.nonzero(covers)
    return np.stack([starts[start_index], vehicles[vehicle_index]], axis=1).astype(np.int64)


def make_window(simulation: Simulation, start: int, ego: int, rng: np.random.Generator) -> Scenario | Skip:
    """The scenario of the window starting at step ``start`` around ego track ``ego``."""
    run, tracks = simulation.run, simulation.tracks
    last_history = start + HISTORY_STEPS - 1
    scenario_id = f"{run.name}-{start:05d}-{tracks.ids[ego]}"
    present = np.flatnonzero((tracks.first <= last_history) & (tracks.last >= last_history))
    position = tracks.states[tracks.offset[present] + last_history - tracks.first[present], :2].astype(np.float64)
    ego_position = tracks.states[tracks.offset[ego] + last_history - tracks.first[ego], :2].astype(np.float64)
    distance = np.linalg.norm(position - ego_position, axis=1)
    near = (distance <= run.agent_radius) & (present != ego)
    order = np.argsort(distance[near], kind="stable")
    agents = np.concatenate([[ego], present[near][order]]).astype(np.int64)  # ego first, then by distance
    agent_distance = np.concatenate([[0.0], distance[near][order]])

    steps = np.arange(start, start + WINDOW_STEPS)
    rows, valid = tracks.rows(agents, steps)  # [N, T]
    states = tracks.states[rows]  # [N, T, F]
    states[~valid] = 0.0
    if not valid.any() or not valid[0].all():
        return Skip(scenario_id, "window has no agent valid over it (ego track incomplete)")

    full = valid.all(axis=1)
    travelled = np.linalg.norm(np.diff(states[:, :, :2], axis=1), axis=-1).sum(axis=1)  # [N] metres
    movers = full & (travelled >= 1.0)
    movers[0] = False
    focal_pool = np.flatnonzero(movers & (agent_distance <= run.focal_radius))
    if len(focal_pool) == 0:
        focal_pool = np.flatnonzero(movers)
    focal = int(rng.choice(focal_pool)) if len(focal_pool) else 0
    scored = valid[:, HISTORY_STEPS - 1] & valid[:, HISTORY_STEPS:].all(axis=1)

    map_points, map_valid, map_type = simulation.road.query(ego_position, run.map_radius)
    return Scenario(
        scenario_id=scenario_id,
        source=SOURCE,
        states=states,
        valid=valid,
        agent_type=tracks.agent_type[agents].copy(),
        track_ids=tracks.ids[agents].copy(),
        ego_index=0,
        focal_index=focal,
        scored=scored,
        history_steps=HISTORY_STEPS,
        future_steps=FUTURE_STEPS,
        time_step=TIME_STEP,
        map_points=map_points,
        map_valid=map_valid,
        map_type=map_type,
        metadata={"network": run.network.name, "seed": run.seed, "split": run.split, "start_time": start * TIME_STEP},
    )


def cut_windows(simulation: Simulation) -> Iterator[Scenario | Skip]:
    """Up to ``run.windows`` windows, (start, ego) pairs drawn at random (seeded) from all candidates.

    Start times run every ``run.stride`` seconds after ``run.warmup``; an ego is a motor vehicle
    recorded over the whole window. Windows come out in time order.
    """
    run, tracks = simulation.run, simulation.tracks
    if len(tracks) == 0:
        return
    stride = max(1, int(round(run.stride / TIME_STEP)))
    first_start = int(round(run.warmup / TIME_STEP))
    last_start = int(tracks.last.max()) - WINDOW_STEPS + 1
    starts = np.arange(first_start, last_start + 1, stride, dtype=np.int64)
    pairs = window_candidates(tracks, starts)
    rng = np.random.default_rng([run.seed, 3])
    if len(pairs) > run.windows:
        chosen = np.sort(rng.choice(len(pairs), size=run.windows, replace=False))
        pairs = pairs[chosen]
    for start, ego in pairs:
        yield make_window(simulation, int(start), int(ego), rng)


def simulate_windows(run: SimulationRun, scratch: str | None = None) -> Iterator[Scenario | Skip]:
    """Work-item converter for ``write_cache``: one run -> its windows; a failed run -> one Skip.
    Simulation files go to a temporary folder in ``scratch`` (``generate_benchmark``: the cache's
    work folder, which the next conversion empties if a SIGKILL left anything there)."""
    try:
        simulation = simulate(run, scratch=scratch)
    except (SumoError, NetworkError) as error:
        yield Skip(run.name, f"{type(error).__name__}: {error}")
        return
    yield from cut_windows(simulation)


# ----------------------------------------------------------------------------- benchmark


DEFAULT_TRAIN_WINDOWS = 20_000
DEFAULT_VAL_WINDOWS = 3_000
DEFAULT_TEST_WINDOWS = 3_000


# Stored per window (the loader reads at most these): SUMO windows average 18 agents, 95th percentile 47.
DEFAULT_MAX_AGENTS = 32
DEFAULT_MAX_POLYLINES = 128


def generate_benchmark(
    out_dir: str | os.PathLike,
    train_windows: int = DEFAULT_TRAIN_WINDOWS,
    val_windows: int = DEFAULT_VAL_WINDOWS,
    test_windows: int = DEFAULT_TEST_WINDOWS,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    networks: Sequence[NetworkSpec] = NETWORKS,
    windows_per_run: int = 1000,
    config: CacheConfig | None = None,
) -> dict[str, CacheSummary]:
    """Simulate and write the SUMO benchmark: ``out_dir/{train,val,test}`` scenario caches.

    Each split's windows come from its own simulation runs (seeds from ``run_seed``); one run is one
    work item and one shard, so an interrupted call resumes run by run. Returns split -> summary.
    """
    out = Path(out_dir)
    sizes = {"train": train_windows, "val": val_windows, "test": test_windows}
    summaries: dict[str, CacheSummary] = {}
    for split, windows in sizes.items():
        if windows < 0:
            raise ValueError(f"{split}_windows must be >= 0, got {windows}")
        if windows == 0:
            continue
        runs = plan_runs(split, windows, seed, networks, windows_per_run)
        summary = write_cache(
            out / split,
            runs,
            functools.partial(simulate_windows, scratch=str(work_folder(out / split))),
            source=SOURCE,
            split=split,
            time_step=TIME_STEP,
            history_steps=HISTORY_STEPS,
            future_steps=FUTURE_STEPS,
            config=config or CacheConfig(max_agents=DEFAULT_MAX_AGENTS, max_polylines=DEFAULT_MAX_POLYLINES),
            items_per_shard=1,
            workers=workers,
            extra={"seed": seed, "windows": windows, "networks": [spec.name for spec in networks]},
            progress=progress,
        )
        if summary.count < windows:
            warnings.warn(f"SUMO benchmark {split}: {summary.count} of {windows} windows ({len(summary.skipped)} skipped)")
        summaries[split] = summary
    return summaries


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rmp data sumo OUT``."""
    parser.add_argument("out", type=Path, help="output folder (gets train/, val/, test/ caches)")
    parser.add_argument("--train-windows", type=int, default=DEFAULT_TRAIN_WINDOWS, help="training windows (default %(default)s)")
    parser.add_argument("--val-windows", type=int, default=DEFAULT_VAL_WINDOWS, help="validation windows (default %(default)s)")
    parser.add_argument("--test-windows", type=int, default=DEFAULT_TEST_WINDOWS, help="test windows (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; the same seed gives the same data")
    parser.add_argument("--workers", type=count_argument, default=2, help="simulations run in parallel")
    parser.add_argument("--max-agents", type=count_argument, default=DEFAULT_MAX_AGENTS,
                        help="agents stored per window, nearest first")
    parser.add_argument("--max-polylines", type=count_argument, default=DEFAULT_MAX_POLYLINES,
                        help="map polylines stored per window, nearest first")
    parser.add_argument("--networks", default=None,
                        help="comma-separated subset of the networks (default: all of " + ", ".join(spec.name for spec in NETWORKS) + ")")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def run(args: argparse.Namespace) -> int:
    """Entry of ``rmp data sumo``: generate the benchmark and print a summary; 0 on success."""
    began = time.perf_counter()
    networks = NETWORKS
    if getattr(args, "networks", None):
        names = [name.strip() for name in args.networks.split(",") if name.strip()]
        unknown = sorted(set(names) - {spec.name for spec in NETWORKS})
        if unknown:
            raise ValueError(f"unknown SUMO networks {unknown}; choose from {[spec.name for spec in NETWORKS]}")
        networks = tuple(spec for spec in NETWORKS if spec.name in names)
    summaries = generate_benchmark(
        args.out,
        train_windows=args.train_windows,
        val_windows=args.val_windows,
        test_windows=args.test_windows,
        seed=args.seed,
        workers=args.workers,
        progress=not getattr(args, "no_progress", False),
        config=CacheConfig(max_agents=args.max_agents, max_polylines=args.max_polylines),
        networks=networks,
    )
    elapsed = time.perf_counter() - began
    total = sum(summary.count for summary in summaries.values())
    for split, summary in summaries.items():
        print(f"{split}: {summary.count} windows in {summary.shards} runs, {len(summary.skipped)} skipped -> {summary.path}")
        for skip in summary.skipped[:3]:
            print(f"  skipped {skip['item']}: {skip['reason'].splitlines()[0] if skip['reason'] else ''}")
    print(f"{total} windows in {elapsed:.1f} s ({total / max(elapsed, 1e-9):.0f} windows/s)")
    empty = [split for split, summary in summaries.items() if summary.count == 0]
    if empty:
        print(f"rmp: error: no windows in {empty}; see the skipped runs above", file=sys.stderr)
        return 1
    return 0
