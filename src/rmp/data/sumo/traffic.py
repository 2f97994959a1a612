"""Traffic: random demand on a network, SUMO's simulation of it at 10 Hz, and its floating-car data
(FCD) read into contiguous tracks::

    SimulationRun --build_network--> net.net.xml --randomTrips--> trips --sumo--> fcd.parquet
        --read_fcd--> Tracks  (``simulate``: all of it, in a temporary folder)

With an ``EpisodeScript`` SUMO runs under TraCI and some vehicles brake, stop or change lanes on
command (``rmp.data.sumo.episodes``); the FCD is the same kind of file either way.

Units: metres, seconds, radians (counter-clockwise from +x) unless a name says otherwise; SUMO's own
angles are navigational degrees (0 = north, clockwise).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import Sequence

import numpy as np

from rmp.data.sumo.episodes import Episode, EpisodeScript, run_scripted
from rmp.data.sumo.networks import NetworkError, NetworkSpec, RoadMap, build_network, read_network
from rmp.data.sumo.tools import SumoError, _binary, _call, sumo_home
from rmp.data.sumo.versions import V1, BenchmarkVersion, assign_drivers, base_type_id
from rmp.scenario import HEADING, LENGTH, NUM_FEATURES, VX, VY, WIDTH, X, Y, AgentType


TIME_STEP = 0.1  # seconds between recorded steps (SUMO --step-length)
# FCD columns SUMO writes: front-bumper x, y, navigational angle, speed, and the lane with the
# front bumper's position along it (metres from the lane's start), which decide who follows whom
FCD_ATTRIBUTES = "x,y,angle,speed,lane,pos"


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


def vehicle_type(type_id: str) -> VehicleType:
    """The ``VehicleType`` of a vType id of ours, a driver's own (``car.17``) included; else SUMO's default."""
    return VEHICLE_TYPES.get(base_type_id(type_id), FALLBACK_TYPE)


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
    # the benchmark version (window length, drivers, demand); left out of the run's text, which names
    # a cache's work items, so a v1 cache keeps the plan it always had (a cache of another version
    # names it in its manifest's ``extra`` and has other horizons)
    version: BenchmarkVersion = dataclasses.field(default=V1, repr=False)

    @property
    def name(self) -> str:
        return f"{self.split}-{self.network.name}-{self.seed}"


# ----------------------------------------------------------------------------- demand and simulation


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


def make_demand(spec: NetworkSpec, network: Path, seed: int, duration: float, workdir: Path,
                version: BenchmarkVersion = V1) -> tuple[list[Path], dict[str, str], list[Path]]:  # fmt: skip
    """Random trips for vehicles (and bicycles, pedestrians where ``spec`` asks for them), at the rates
    of ``version``; where it spreads drivers, every vehicle and bicycle trip gets a driver vType of its
    own (``rmp.data.sumo.versions``).

    Returns the trip files (in loading order), agent id -> vType id, and the additional files the
    trips need (the drivers' vTypes; none for ``v1``).
    """
    files, additional, drivers = [], [], []
    driver_rng = np.random.default_rng([seed, 4])
    classes = {vtype.type_id: vtype.vclass for vtype in VEHICLE_TYPES.values()}
    sizes = {vtype.type_id: (vtype.length, vtype.width) for vtype in VEHICLE_TYPES.values()}
    vehicles = workdir / "vehicles.trips.xml"
    extra = ["--fringe-factor", f"{spec.fringe_factor:g}", "--min-distance", f"{spec.min_trip_distance:g}", "--vclass", "passenger"]
    _random_trips(network, vehicles, sub_seed(seed, 10), duration, spec.vehicle_period, "veh", "car", extra, spec.name, workdir)
    _assign_vehicle_types(vehicles, np.random.default_rng([seed, 2]))
    if version.drivers is not None:
        drivers += assign_drivers(vehicles, version.drivers, classes, sizes, driver_rng, TIME_STEP)
    files.append(vehicles)
    if spec.bicycle_period is not None:
        bicycles = workdir / "bicycles.trips.xml"
        extra = ["--vclass", "bicycle", "--min-distance", "100"]
        period = spec.bicycle_period / version.bicycle_rate
        _random_trips(network, bicycles, sub_seed(seed, 11), duration, period, "bike", BICYCLE_TYPE.type_id, extra, spec.name, workdir)
        if version.drivers is not None:
            drivers += assign_drivers(bicycles, version.drivers, classes, sizes, driver_rng, TIME_STEP)
        files.append(bicycles)
    if spec.pedestrian_period is not None:
        pedestrians = workdir / "pedestrians.trips.xml"
        extra = ["--pedestrians", "--min-distance", "50", "--max-distance", "600"]
        period, type_id = spec.pedestrian_period / version.pedestrian_rate, PEDESTRIAN_TYPE.type_id
        _random_trips(network, pedestrians, sub_seed(seed, 12), duration, period, "ped", type_id, extra, spec.name, workdir)
        files.append(pedestrians)
    types = read_route_types(files)
    if not types:
        raise NetworkError(f"network {spec.name!r}: randomTrips produced no trips (no usable edges?)")
    if drivers:
        path = workdir / "drivers.add.xml"
        path.write_text("<additional>\n" + "\n".join(drivers) + "\n</additional>\n")
        additional.append(path)
    return files, types, additional


def sumo_command(
    network: Path,
    routes: Sequence[Path],
    additional: Sequence[Path],
    output: Path,
    duration: float,
    seed: int,
    extra_options: Sequence[str] = (),
) -> list[str]:
    """The ``sumo`` command line that simulates ``duration`` seconds at ``TIME_STEP`` and writes the FCD
    (``FCD_ATTRIBUTES``) to ``output`` as parquet."""
    command = [_binary("sumo"), "-n", str(network), "--begin", "0", "--end", f"{duration:.1f}"]
    if routes:
        command += ["-r", ",".join(str(path) for path in routes)]
    if additional:
        command += ["-a", ",".join(str(path) for path in additional)]
    command += [
        "--step-length", f"{TIME_STEP:g}", "--seed", str(seed),
        "--fcd-output", str(output), "--fcd-output.attributes", FCD_ATTRIBUTES, "--output.column-header", "plain",
        "--ignore-route-errors", "--time-to-teleport.remove", "--collision.action", "remove",
        "--lanechange.duration", "2",  # continuous lane changes instead of 3 m jumps in one step
        "--no-step-log", "--no-warnings", "--duration-log.disable",
        *extra_options,
    ]  # fmt: skip
    return command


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
    """Simulate ``duration`` seconds at ``TIME_STEP`` and write the FCD (``FCD_ATTRIBUTES``) as parquet.

    Raises ``SumoError`` with SUMO's stderr tail and the network ``name`` when SUMO fails.
    """
    command = sumo_command(network, routes, additional, output, duration, seed, extra_options)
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
    its states are ``states[offset[k] : offset[k] + last[k] - first[k] + 1]``. Where the FCD has lanes,
    row ``r`` was on lane ``lane_names[lane[r]]`` (-1: on none, e.g. a person) with its front bumper
    ``lane_position[r]`` metres from the lane's start.
    """

    ids: np.ndarray  # [K] str
    agent_type: np.ndarray  # [K] int8, AgentType
    first: np.ndarray  # [K] int64
    last: np.ndarray  # [K] int64
    offset: np.ndarray  # [K] int64
    states: np.ndarray  # [R, F] float32
    lane: np.ndarray | None = None  # [R] int32, index into lane_names
    lane_names: np.ndarray | None = None  # [L] str, SUMO lane ids
    lane_position: np.ndarray | None = None  # [R] float32, metres

    @property
    def has_lanes(self) -> bool:
        return self.lane is not None and self.lane_position is not None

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
    lane: np.ndarray | None = None,
    lane_names: np.ndarray | None = None,
    lane_position: np.ndarray | None = None,
) -> Tracks:
    """FCD rows (any order) -> contiguous ``Tracks``.

    A track is cut where its id skips a step or jumps farther than ``_jump_limit`` (a teleport or
    re-insertion); the pieces after a cut get ids ``<id>#1``, ``<id>#2``... ``lane`` (codes into
    ``lane_names``, -1 for none) and ``lane_position`` (metres) come with the rows, or not at all.
    """
    ids = np.asarray(ids).astype(str)
    if (lane is None) != (lane_position is None) or (lane is not None and lane_names is None):
        raise ValueError("lane, lane_names and lane_position go together: give all three or none")
    unique, codes = np.unique(ids, return_inverse=True)
    order = np.lexsort((steps, codes))
    codes, steps = codes[order], np.asarray(steps, np.int64)[order]
    x, y, angle, speed = (np.asarray(v, np.float64)[order] for v in (x, y, angle, speed))
    vtypes = [vehicle_type(types.get(agent, "")) for agent in unique]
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
    lanes = {}
    if lane is not None:
        lanes = {"lane": np.asarray(lane, np.int32)[order], "lane_names": np.asarray(lane_names, dtype=str),
                 "lane_position": np.asarray(lane_position, np.float32)[order]}  # fmt: skip
    return Tracks(
        ids=np.array(names, dtype=str),
        agent_type=agent_type,
        first=steps[offset],
        last=steps[end],
        offset=offset.astype(np.int64),
        states=states.astype(np.float32),
        **lanes,
    )


def read_fcd(path: Path, types: dict[str, str]) -> Tracks:
    """Read SUMO's parquet FCD output (columns time, id, x, y, angle, speed, and lane, pos where SUMO
    wrote them) into ``Tracks``."""
    import pyarrow.compute as compute
    import pyarrow.parquet as parquet

    names = parquet.read_schema(path).names
    lanes = "lane" in names and "pos" in names
    table = parquet.read_table(path, columns=["time", "id", "x", "y", "angle", "speed"] + (["lane", "pos"] if lanes else []))
    if table.num_rows == 0:
        raise NetworkError(f"{path}: the simulation recorded no agent (empty FCD)")
    column = {name: table.column(name).to_numpy() for name in ("time", "x", "y", "angle", "speed")}
    ids = table.column("id").to_numpy(zero_copy_only=False)
    steps = np.rint(column["time"] / TIME_STEP).astype(np.int64)
    lane = {}
    if lanes:  # persons walk on no lane: a null lane becomes -1
        encoded = table.column("lane").combine_chunks().dictionary_encode()
        lane = {"lane": compute.fill_null(encoded.indices, -1).to_numpy(zero_copy_only=False),
                "lane_names": np.asarray(encoded.dictionary.to_pylist(), dtype=str),
                "lane_position": compute.fill_null(table.column("pos"), 0.0).to_numpy()}  # fmt: skip
    return tracks_from_rows(ids, steps, column["x"], column["y"], column["angle"], column["speed"], types, **lane)


@dataclasses.dataclass
class Simulation:
    """What one run recorded: its tracks, its road map and the episodes scripted in it (none unless
    ``simulate`` was given an ``EpisodeScript``)."""

    run: SimulationRun
    tracks: Tracks
    road: RoadMap
    episodes: tuple[Episode, ...] = ()


def simulate(
    run: SimulationRun,
    workdir: Path | None = None,
    scratch: str | os.PathLike | None = None,
    script: EpisodeScript | None = None,
) -> Simulation:
    """Build the network, draw demand, run SUMO and read the tracks of ``run``; with ``script``, SUMO
    runs under TraCI and scripts episodes on the motor vehicles (``rmp.data.sumo.episodes``).

    Temporary files go to ``workdir``, else to a temporary folder made in ``scratch`` (default: the
    system's temporary folder) and removed afterwards.
    """
    if workdir is None:
        if scratch is not None:
            Path(scratch).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="rmp-sumo-", dir=scratch) as folder:
            return simulate(run, Path(folder), script=script)
    # the tools run with ``workdir`` as their working folder, so a relative path would be read from
    # inside it (``rmp data sumo data/sumo`` wrote to data/sumo/.work/.../data/sumo/.work/...)
    workdir = Path(workdir).absolute()
    network = build_network(run.network, run.seed, workdir)
    road = read_network(network, run.network.name)
    vtypes = workdir / "vtypes.add.xml"
    write_vtypes(vtypes)
    routes, types, drivers = make_demand(run.network, network, run.seed, run.duration, workdir, run.version)
    fcd = workdir / "fcd.parquet"
    if script is None:
        run_sumo(network, routes, [vtypes, *drivers], fcd, run.duration, run.seed, run.network.name)
        return Simulation(run, read_fcd(fcd, types), road)
    command = sumo_command(network, routes, [vtypes, *drivers], fcd, run.duration, run.seed)
    motor = {agent for agent, type_id in types.items() if vehicle_type(type_id).agent_type == AgentType.VEHICLE}
    episodes = run_scripted(command, run.duration, TIME_STEP, run.seed, motor, script, run.network.name, workdir)
    if not fcd.exists():
        raise SumoError(f"sumo wrote no FCD output for network {run.network.name!r} ({fcd})")
    return Simulation(run, read_fcd(fcd, types), road, tuple(episodes))
