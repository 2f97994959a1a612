import dataclasses

import numpy as np
import pytest

from rmp.data.synthetic import random_scenario
from rmp.scenario import (
    HEADING,
    VX,
    VY,
    X,
    Y,
    ScenarioError,
    SceneFrame,
    denormalize,
    heading_from_positions,
    normalize,
    pack_polylines,
    to_source_frame,
)


def test_normalize_puts_anchor_at_origin_heading_along_x():
    scenario = random_scenario(3)
    scene = normalize(scenario, "focal")
    last = scenario.history_steps - 1
    assert scene.valid[0, last]
    np.testing.assert_allclose(scene.states[0, last, [X, Y]], 0.0, atol=1e-4)
    assert abs(scene.states[0, last, HEADING]) < 1e-6
    # the velocity of the anchor points along +x
    assert scene.states[0, last, VX] > 0 and abs(scene.states[0, last, VY]) < 1e-3


def test_normalize_round_trip_to_source_frame():
    scenario = random_scenario(5)
    back = denormalize(normalize(scenario, "ego"))
    v = scenario.valid
    np.testing.assert_allclose(back.states[v], scenario.states[v], atol=2e-3)
    np.testing.assert_allclose(back.map_points[scenario.map_valid], scenario.map_points[scenario.map_valid], atol=2e-3)
    # predictions made in the scene frame go back with to_source_frame alone
    scene = normalize(scenario, "focal")
    np.testing.assert_allclose(to_source_frame(scene.states[..., :2], scene.frame)[v], scenario.states[v][:, :2], atol=2e-3)


def test_normalize_twice_composes_frames():
    scenario = random_scenario(8)
    twice = normalize(normalize(scenario, "focal"), "ego")
    back = denormalize(twice)
    np.testing.assert_allclose(back.states[scenario.valid], scenario.states[scenario.valid], atol=5e-3)


def test_normalize_without_anchor_history_is_an_error():
    scenario = random_scenario(1)
    scenario.valid[0, : scenario.history_steps] = False
    with pytest.raises(ScenarioError, match="no valid history"):
        normalize(scenario, "focal")


def test_validate_rejects_nan_and_empty():
    scenario = random_scenario(2)
    bad = dataclasses.replace(scenario, states=scenario.states.copy())
    bad.states[0, 0, 0] = np.nan
    with pytest.raises(ScenarioError, match="NaN"):
        bad.validate()
    empty = dataclasses.replace(scenario, valid=np.zeros_like(scenario.valid))
    with pytest.raises(ScenarioError, match="no valid agent"):
        empty.validate()


def test_pack_polylines_keeps_shared_end_points():
    line = np.stack([np.linspace(0, 25, 26), np.zeros(26)], axis=1)
    points, valid, types = pack_polylines([line], [2], points_per_polyline=10, spacing=1.0)
    assert points.shape == (3, 10, 2) and types.tolist() == [2, 2, 2]
    assert points[0, 9, 0] == points[1, 0, 0] == 9.0
    assert valid.sum() == 10 + 10 + 8
    assert points[valid][:, 0].max() == 25.0


def test_heading_from_positions_carries_last_reliable_value():
    xy = np.array([[[0, 0], [1, 1], [2, 2], [2, 2], [2, 2]]], dtype=float)
    valid = np.ones((1, 5), bool)
    heading = heading_from_positions(xy, valid)
    np.testing.assert_allclose(heading[0], [0.0] + [np.pi / 4] * 4)  # cell 0 has no past: unknown (0)


def test_scene_frame_compose_matches_sequential_transforms():
    outer, inner = SceneFrame(10, -3, 0.7), SceneFrame(2, 5, -1.9)
    from rmp.scenario import transform_points

    p = np.array([[1.0, 2.0]])
    seq = transform_points(transform_points(p, outer), inner)
    np.testing.assert_allclose(transform_points(p, outer.compose(inner)), seq, atol=1e-9)


# ----------------------------------------------------------------------------- vectorised paths vs plain loops


def _pack_reference(polylines, types, p, spacing):
    """``pack_polylines`` written out one polyline at a time (resampling shared: it is vectorised alone)."""
    from rmp.scenario import _resample_lines

    lines, kinds = [], []
    for line, kind in zip(polylines, types):
        line = np.asarray(line, dtype=np.float64)[:, :2]
        line = line[np.isfinite(line).all(axis=1)]
        if len(line):
            lines.append(line)
            kinds.append(int(kind))
    if not lines:
        return np.zeros((0, p, 2), np.float32), np.zeros((0, p), bool), np.zeros(0, np.int8)
    sizes = np.array([len(line) for line in lines])
    flat = np.concatenate(lines)
    if spacing is not None:
        flat, sizes = _resample_lines(flat, sizes, spacing)
    rows, valid, row_types = [], [], []
    for line, size, kind in zip(np.split(flat, np.cumsum(sizes)[:-1]), sizes, kinds):
        starts = [0] if size <= p else range(0, size - 1, p - 1)
        for start in starts:
            piece = line[start : start + p]
            rows.append(np.concatenate([piece, np.zeros((p - len(piece), 2))]))
            valid.append(np.arange(p) < len(piece))
            row_types.append(kind)
    return np.array(rows).astype(np.float32), np.array(valid), np.array(row_types, dtype=np.int8)


def _random_polylines(rng):
    lines, types = [], []
    for _ in range(int(rng.integers(0, 30))):
        size = int(rng.choice([1, 2, 3, 10, 40, 200]))
        line = rng.normal(size=(size, int(rng.choice([2, 3])))).cumsum(axis=0) * rng.choice([0.0, 0.3, 5.0])
        line += rng.choice([0.0, 4.0e6])  # UTM-sized coordinates
        if rng.random() < 0.2:
            line[rng.integers(0, size)] = np.nan  # dropped; a one-point line vanishes
        lines.append(line.astype(rng.choice([np.float32, np.float64])))
        types.append(int(rng.integers(0, 4)))
    return lines, types


def test_pack_polylines_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    for trial in range(60):
        lines, types = _random_polylines(rng)
        for p, spacing in ((10, 2.0), (2, 0.5), (20, None), (5, 1.0)):
            got = pack_polylines(lines, types, p, spacing)
            want = _pack_reference(lines, types, p, spacing)
            for a, b in zip(got, want, strict=True):
                assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (trial, p, spacing)


def test_normalize_matches_the_whole_array_transform():
    from rmp.scenario import anchor_frame, transform_points

    for seed in range(20):
        scenario = random_scenario(seed)
        scenario.map_valid[:, -3:] &= np.random.default_rng(seed).random(scenario.map_valid[:, -3:].shape) < 0.5
        frame = anchor_frame(scenario)
        want = transform_points(scenario.map_points, frame)  # every point, padding included, then zeroed
        want[~scenario.map_valid] = 0.0
        assert normalize(scenario).map_points.tobytes() == want.astype(np.float32).tobytes()
