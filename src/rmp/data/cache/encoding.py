"""One scenario -> one cache row: the fixed-shape arrays of ``rmp.data.cache.ARRAYS``, in the scene frame.

Every scenario a reader makes passes ``check_values`` (NaN, infinite or physically impossible values,
named); ``encode`` then keeps the ``max_agents`` nearest agents and the ``max_polylines`` map pieces
that matter most to the predicted agents (``rank_polylines``), padding the rest, and stores who
chose the ego and whom it constrains where the reader recorded it (``ego_arrays``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmp.scenario import (
    HEADING,
    LENGTH,
    NUM_FEATURES,
    VX,
    VY,
    WIDTH,
    X,
    Y,
    Scenario,
    ScenarioError,
    Visibility,
    last_observed,
    normalize,
    pack_flat_polylines,
)


@dataclasses.dataclass
class CacheConfig:
    """How scenarios are stored. Agents and polylines beyond the caps are dropped, farthest first."""

    max_agents: int = 64
    max_polylines: int = 256
    points_per_polyline: int = 10
    polyline_spacing: float | None = 2.0  # metres between map points (pieces of 18 m); None keeps the source's points
    anchor: str = "focal"  # whose last observed state defines the scene frame
    id_length: int | None = None  # characters kept of track and scenario ids (None: whole ids, as the source wrote them)


def _nearest_agents(scenario: Scenario, anchor: int, cap: int) -> np.ndarray:
    """Agent order: anchor first, ego second, then by distance at the last observed step."""
    last = last_observed(scenario.valid, scenario.history_steps)
    n = scenario.num_agents
    # agents with no history are ranked by their first valid cell
    first = np.argmax(scenario.valid, axis=1)
    step = np.where(last >= 0, last, first)
    xy = scenario.states[np.arange(n), step][:, [X, Y]]
    dist = np.linalg.norm(xy, axis=1)  # the scenario is already in the anchor's frame
    dist[~scenario.valid.any(axis=1)] = np.inf
    dist[last < 0] += 1e6  # agents seen only in the future come after those with a history
    dist[scenario.ego_index] = -1.0
    dist[anchor] = -2.0
    order = np.argsort(dist, kind="stable")
    order = order[np.isfinite(dist[order])]
    return order[:cap]


# metres about the focal agent whose map pieces come before any other agent's (``rank_polylines``):
# the range of the lanes it can reach within a few seconds at urban speeds
FOCAL_RADIUS = 30.0


def rank_polylines(
    points: np.ndarray,
    point_valid: np.ndarray,
    states: np.ndarray,
    valid: np.ndarray,
    scored: np.ndarray,
    history_steps: int,
    ego_index: int,
) -> np.ndarray:
    """Polyline order: the focal agent's surroundings first, then nearest first to the other agents
    that are predicted.

    ``points`` [S, P, 2], ``point_valid`` [S, P] in the scene frame (the anchor, the focal agent, at
    the origin); ``states`` [K, T, F], ``valid`` [K, T], ``scored`` [K] of the kept agents. A
    polyline's key is ``min(d_focal, d_others + FOCAL_RADIUS)``: ``d_focal`` its distance to the
    anchor, ``d_others`` to the nearest of the scored agents and the ego, each at its last observed
    history position. So every piece within ``FOCAL_RADIUS`` of the focal agent comes before any
    piece that only another agent pulls in, however near that agent (in Argoverse 2 the scored agents
    and the AV are often 100 m away, and sharing the budget with them starved the focal agent's
    lanes); beyond it the slots go to whichever predicted agent is nearest. Other agents do not pull
    map pieces in: with many of them the map would be spread over the whole scene and thin out where
    predictions are made.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    last = last_observed(valid, history_steps)
    chosen = np.asarray(scored, dtype=bool).copy()
    if 0 <= int(ego_index) < len(chosen):
        chosen[int(ego_index)] = True
    chosen &= last >= 0
    others = states[np.flatnonzero(chosen), last[chosen]][:, [X, Y]].astype(np.float64)  # [Q, 2]
    valid_points = points[point_valid].astype(np.float64)  # [V, 2], row by row
    counts = point_valid.sum(axis=1)  # [S]
    focal = (valid_points * valid_points).sum(axis=1)  # [V] squared distance to the anchor
    nearest = np.full(len(valid_points), np.inf)  # [V] squared distance to the nearest other agent
    for chunk in range(0, len(others), 8):  # bounded memory: [V, 8] distances at a time
        dx = valid_points[:, 0, None] - others[None, chunk : chunk + 8, 0]
        dy = valid_points[:, 1, None] - others[None, chunk : chunk + 8, 1]
        nearest = np.minimum(nearest, (dx * dx + dy * dy).min(axis=1))
    key = np.full(len(points), np.inf)
    rows = counts > 0
    if rows.any():  # sqrt after the min: the same values as the min of np.linalg.norm (sqrt is monotone)
        starts = (np.cumsum(counts) - counts)[rows]
        key[rows] = np.minimum(np.sqrt(np.minimum.reduceat(focal, starts)),
                               np.sqrt(np.minimum.reduceat(nearest, starts)) + FOCAL_RADIUS)
    return np.argsort(key, kind="stable")


# The largest physically sensible magnitude of each quantity; beyond it a value is a unit or parsing
# error (a 1e30 coordinate), not a road user, and would blow up the loss.
BOUNDS = {
    "position": 1.0e7,  # metres from the source origin (UTM northings reach 1e7)
    "speed": 200.0,  # metres per second, per velocity component
    "size": 100.0,  # metres, length and width
    "heading": 1.0e3,  # radians (headings need not be wrapped, but not absurd)
}
BOUND_UNITS = {"position": "m", "speed": "m/s", "size": "m", "heading": "rad"}
FLOAT32_MAX = float(np.finfo(np.float32).max)


def bound_text(what: str) -> str:
    """The physical bound of ``what`` (a ``BOUNDS`` key) in words: ``|position| <= 1e+07 m``."""
    return f"|{what}| <= {BOUNDS[what]:g} {BOUND_UNITS[what]}"


def _problem(what: str, value: float, float32: bool) -> str:
    """Why one value is refused: NaN, infinite, or finite but out of the physical bound."""
    if np.isnan(value):
        return "is NaN"
    if np.isinf(value) and float32:  # a finite source value above 3.4e38 (say 1e300) overflows float32
        return (f"is infinite or was above {FLOAT32_MAX:.3g} in the source (too large for float32); "
                f"out of the physical bound {bound_text(what)}")
    if np.isinf(value):
        return "is infinite"
    return f"is out of the physical bound {bound_text(what)}"


def check_values(scenario: Scenario) -> None:
    """Raise ``ScenarioError`` naming the first agent / polyline whose valid cells are NaN, infinite or
    out of the physical ``BOUNDS`` (every reader's scenarios pass through here before they are stored)."""
    valid = np.asarray(scenario.valid, bool)
    if np.shape(scenario.states)[:2] != valid.shape:
        return  # a shape error: ``Scenario.validate`` names it
    float32 = np.asarray(scenario.states).dtype == np.float32
    agents, steps = np.nonzero(valid)  # [V] the valid cells, row by row; only they are checked
    states = np.asarray(scenario.states)[agents, steps].astype(np.float64)  # [V, F]
    checks = (("position", [X, Y]), ("speed", [VX, VY]), ("size", [LENGTH, WIDTH]), ("heading", [HEADING]))
    for what, columns in checks:
        values = states[:, columns]
        bad = ~(np.abs(values) <= BOUNDS[what])  # NaN compares False: caught as well
        cells = bad.any(axis=-1)
        if cells.any():
            cell = int(np.argmax(cells))
            agent, step = int(agents[cell]), int(steps[cell])
            example = values[cell]
            first = float(example[np.flatnonzero(bad[cell])[0]])
            raise ScenarioError(f"scenario {str(scenario.scenario_id)!r}: agent {str(scenario.track_ids[agent])!r} step {step}: "
                                f"{what} {example.tolist()} {_problem(what, first, float32)} ({int(cells.sum())} cells like it)")
    points = np.asarray(scenario.map_points)
    if points.size and np.shape(scenario.map_valid) == points.shape[:2]:
        lines, columns = np.nonzero(np.asarray(scenario.map_valid, bool))  # [M] the valid points, row by row
        values = points[lines, columns].astype(np.float64)  # [M, 2]
        bad = ~(np.abs(values) <= BOUNDS["position"])
        wrong = bad.any(axis=-1)
        if wrong.any():
            k = int(np.argmax(wrong))
            line, point = int(lines[k]), int(columns[k])
            first = float(values[k][np.flatnonzero(bad[k])[0]])
            float32 = points.dtype == np.float32
            raise ScenarioError(f"scenario {str(scenario.scenario_id)!r}: map polyline {line} point {point}: "
                                f"{values[k].tolist()} {_problem('position', first, float32)} "
                                f"({int(wrong.sum())} points like it)")


def ego_arrays(scenario: Scenario, order: np.ndarray, max_agents: int) -> dict[str, np.ndarray]:
    """The optional ``EGO_ARRAYS`` of one row, from what the reader recorded in ``scenario.metadata``
    (``rmp data sumo --ego interacting``): ``ego_rule`` int8 (index into ``rmp.data.sumo.EGO_RULES``),
    ``ego_episode`` int8 (index into ``rmp.data.sumo.EPISODE_KINDS``, -1: none) and, where the metadata
    has it, ``follows_ego`` bool [max_agents] (rows ``order`` [K] of the scenario's agents, padded False).

    ``{}`` without an ``ego_rule``, or for an ego drawn at random (rule ``random``): nothing chose it
    for whom it constrains, and the random benchmark's cache stays byte for byte what it always was.
    """
    metadata = scenario.metadata
    rule = metadata.get("ego_rule")
    if rule is None or rule == "random":
        return {}
    from rmp.data.sumo.egos import EGO_RULES  # here: the SUMO package imports the cache
    from rmp.data.sumo.episodes import EPISODE_KINDS

    episode = metadata.get("ego_episode")
    if rule not in EGO_RULES or not (episode is None or episode in EPISODE_KINDS):
        raise ScenarioError(f"scenario {scenario.scenario_id!r}: ego_rule {rule!r} / ego_episode {episode!r} in its metadata; "
                            f"expected one of {EGO_RULES} / one of {EPISODE_KINDS} or None")
    row = {"ego_rule": np.int8(EGO_RULES.index(rule)),
           "ego_episode": np.int8(-1 if episode is None else EPISODE_KINDS.index(episode))}
    if "follows_ego" in metadata:
        follows = np.asarray(metadata["follows_ego"])
        if follows.shape != (scenario.num_agents,) or follows.dtype != bool:
            raise ScenarioError(f"scenario {scenario.scenario_id!r}: follows_ego {follows.dtype} {follows.shape} in its "
                                f"metadata; expected bool ({scenario.num_agents},), one per agent")
        row["follows_ego"] = np.zeros(max_agents, bool)
        row["follows_ego"][: len(order)] = follows[order]
    return row


def encode(scenario: Scenario, config: CacheConfig, num_steps: int) -> dict[str, np.ndarray]:
    """One scenario -> the fixed-shape arrays of one cache row, in the scene frame."""
    check_values(scenario)  # first: it says *which* value is wrong and why, ``validate`` only "NaN or infinite"
    scenario.validate()
    if scenario.num_steps != num_steps:
        raise ScenarioError(f"scenario {scenario.scenario_id!r} has {scenario.num_steps} steps, cache expects {num_steps}")
    scene = normalize(scenario, config.anchor)
    anchor = scene.anchor_index(config.anchor)
    order = _nearest_agents(scene, anchor, config.max_agents)
    a, t = config.max_agents, num_steps
    k = len(order)
    row: dict[str, np.ndarray] = {}
    states = np.zeros((a, t, NUM_FEATURES), np.float32)
    states[:k] = scene.states[order]
    valid = np.zeros((a, t), bool)
    valid[:k] = scene.valid[order]
    states[~valid] = 0.0
    row["states"], row["valid"] = states, valid
    row["agent_type"] = np.full(a, -1, np.int8)
    row["agent_type"][:k] = scene.agent_type[order]
    track_ids = [str(tid)[: config.id_length] for tid in scene.track_ids[order]]
    row["track_ids"] = np.full(a, "", dtype=f"<U{max([1] + [len(t) for t in track_ids])}")
    row["track_ids"][:k] = track_ids
    row["scored"] = np.zeros(a, bool)
    row["scored"][:k] = scene.scored[order]
    position = {int(old): new for new, old in enumerate(order)}
    row["focal_index"] = np.int16(position[scene.focal_index]) if scene.focal_index in position else np.int16(0)
    row["ego_index"] = np.int16(position[scene.ego_index])
    row["num_agents"] = np.int16(min(scene.num_agents, np.iinfo(np.int16).max))
    if scene.visibility is not None:
        vis = np.full((a, t), int(Visibility.UNKNOWN), np.int8)
        vis[:k] = scene.visibility[order]
        row["visibility"] = vis
    row.update(ego_arrays(scene, order, a))

    counts = scene.map_valid.sum(axis=1)  # [S] valid points per row: its polyline, back to back in map_points[map_valid]
    points, point_valid, types = pack_flat_polylines(scene.map_points[scene.map_valid], counts, scene.map_type,
                                                     config.points_per_polyline, config.polyline_spacing)
    keep = rank_polylines(points, point_valid, states[:k], valid[:k], row["scored"][:k], scene.history_steps,
                          row["ego_index"])[: config.max_polylines]
    m, p = config.max_polylines, config.points_per_polyline
    row["map_points"] = np.zeros((m, p, 2), np.float32)
    row["map_valid"] = np.zeros((m, p), bool)
    row["map_type"] = np.full(m, -1, np.int8)
    row["map_points"][: len(keep)] = points[keep]
    row["map_valid"][: len(keep)] = point_valid[keep]
    row["map_type"][: len(keep)] = types[keep]
    row["frame"] = scene.frame.as_array()
    row["scenario_id"] = np.array(str(scene.scenario_id)[: config.id_length])
    return row
