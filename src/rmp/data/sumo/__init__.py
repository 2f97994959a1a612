"""The embedded SUMO benchmark: simulated traffic cut into scenario windows.

Each *simulation run* (one work item of the cache writer) builds or picks a road network,
draws random demand for it (cars and other motor vehicles, plus bicycles and pedestrians where
the network has room for them), runs SUMO at 10 Hz with floating-car-data output and cuts the
recorded tracks into windows of 2 s history + 3 s future (6 s in the benchmark version ``v2``)
around ego vehicles (any vehicle, or with ``ego="interacting"`` one that leads or crosses a scored
agent, in traffic where some vehicles brake, stop or change lanes on command)::

    NetworkSpec + seed --netgenerate / shipped net--> net.net.xml --randomTrips--> trips
        --sumo--> fcd.parquet --read_fcd--> Tracks --cut_windows--> Scenario, Scenario, ...

One module per stage: ``networks`` (specs, netgenerate, network files -> map polylines),
``versions`` (what a window holds and how varied its drivers are), ``traffic`` (demand, the
simulation, FCD -> tracks), ``episodes`` (scripted braking, stops and lane changes through TraCI),
``egos`` (who leads or crosses whom), ``windows`` (runs per split, tracks -> scenario windows,
``rmp data sumo``); ``tools`` runs SUMO's binaries.

Everything runs offline with the binaries of the ``eclipse-sumo`` package (``sumo.SUMO_HOME``).
Splits come from disjoint simulation seeds, so no window is shared between train, val and test,
and the same seed gives the same data.

Units: metres, seconds, radians (counter-clockwise from +x) unless a name says otherwise; SUMO's
own angles are navigational degrees (0 = north, clockwise).
"""

from rmp.data.sumo.egos import (
    CROSSING_DISTANCE,
    EGO_POLICIES,
    EGO_RULES,
    FOLLOW_DISTANCE,
    SAME_DIRECTION,
    check_ego_policy,
    constant_velocity_error,
    in_lane_followers,
    path_crossers,
)
from rmp.data.sumo.episodes import EPISODE_KINDS, Episode, EpisodeScript, run_scripted
from rmp.data.sumo.networks import (
    DEFAULT_LANE_WIDTH,
    NETWORKS,
    NetworkError,
    NetworkSpec,
    RoadMap,
    build_network,
    offset_polyline,
    read_network,
)
from rmp.data.sumo.tools import SumoError, sumo_home
from rmp.data.sumo.traffic import (
    BICYCLE_TYPE,
    FALLBACK_TYPE,
    FCD_ATTRIBUTES,
    PEDESTRIAN_TYPE,
    SUMO_DEFAULT_SIZES,
    TIME_STEP,
    VCLASS_AGENT_TYPE,
    VEHICLE_MIX,
    VEHICLE_TYPES,
    Simulation,
    SimulationRun,
    Tracks,
    VehicleType,
    fcd_to_states,
    make_demand,
    read_fcd,
    read_route_types,
    run_sumo,
    simulate,
    sub_seed,
    sumo_command,
    tracks_from_rows,
    vehicle_type,
    write_vtypes,
)
from rmp.data.sumo.versions import (
    DRIVER_SEPARATOR,
    V1,
    V2,
    VERSIONS,
    BenchmarkVersion,
    DriverSpread,
    assign_drivers,
    base_type_id,
    benchmark_version,
    draw_driver,
)
from rmp.data.sumo.windows import (
    DEFAULT_MAX_AGENTS,
    DEFAULT_MAX_POLYLINES,
    DEFAULT_TEST_WINDOWS,
    DEFAULT_TRAIN_WINDOWS,
    DEFAULT_VAL_WINDOWS,
    EGOS_PER_START,
    EPISODE_LEAD_STEPS,
    FUTURE_STEPS,
    HISTORY_STEPS,
    RUNS_PER_SPLIT_LIMIT,
    SOURCE,
    SPLIT_CODES,
    SPLITS,
    WINDOW_STEPS,
    add_arguments,
    cut_windows,
    ego_episode,
    generate_benchmark,
    interacting_pairs,
    interacting_rule,
    make_window,
    plan_runs,
    run,
    run_seed,
    simulate_windows,
    window_agents,
    window_candidates,
)

__all__ = [
    "BICYCLE_TYPE", "BenchmarkVersion", "CROSSING_DISTANCE", "DRIVER_SEPARATOR", "DriverSpread", "V1", "V2", "VERSIONS",
    "assign_drivers", "base_type_id", "benchmark_version", "draw_driver", "vehicle_type", "DEFAULT_LANE_WIDTH", "DEFAULT_MAX_AGENTS", "DEFAULT_MAX_POLYLINES",
    "DEFAULT_TEST_WINDOWS", "DEFAULT_TRAIN_WINDOWS", "DEFAULT_VAL_WINDOWS", "EGOS_PER_START", "EGO_POLICIES", "EGO_RULES",
    "EPISODE_KINDS", "EPISODE_LEAD_STEPS", "Episode", "EpisodeScript", "FALLBACK_TYPE", "FCD_ATTRIBUTES",
    "FOLLOW_DISTANCE", "FUTURE_STEPS", "HISTORY_STEPS", "NETWORKS", "NetworkError", "NetworkSpec", "PEDESTRIAN_TYPE",
    "RUNS_PER_SPLIT_LIMIT", "RoadMap", "SAME_DIRECTION", "SOURCE", "SPLITS", "SPLIT_CODES", "SUMO_DEFAULT_SIZES",
    "Simulation", "SimulationRun", "SumoError", "TIME_STEP", "Tracks", "VCLASS_AGENT_TYPE", "VEHICLE_MIX",
    "VEHICLE_TYPES", "VehicleType", "WINDOW_STEPS", "add_arguments", "build_network", "check_ego_policy",
    "constant_velocity_error", "cut_windows", "ego_episode", "fcd_to_states", "generate_benchmark", "in_lane_followers",
    "interacting_pairs", "interacting_rule", "make_demand", "make_window", "offset_polyline", "path_crossers",
    "plan_runs", "read_fcd", "read_network", "read_route_types", "run", "run_scripted", "run_seed", "run_sumo",
    "simulate", "simulate_windows", "sub_seed", "sumo_command", "sumo_home", "tracks_from_rows", "window_agents",
    "window_candidates", "write_vtypes",
]  # fmt: skip
