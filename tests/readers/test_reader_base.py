from __future__ import annotations

import numpy as np
import pytest

from rmp.data.readers import ReaderError, available_readers, get_reader, plan_dataset
from rmp.data.readers.base import PolylineIndex, carry_forward, resample_count, resample_many


def test_resample_many_matches_one_by_one():
    rng = np.random.default_rng(0)
    lines = [rng.normal(size=(k, 3)).cumsum(0) for k in (2, 3, 7, 1, 5)] + [np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]])]
    for line, got in zip(lines, resample_many(lines, 10)):
        np.testing.assert_allclose(got, resample_count(line, 10), atol=1e-9)


def test_polyline_index_cuts_long_lines_and_queries():
    long = np.stack([np.arange(300.0), np.zeros(300)], axis=1)
    index = PolylineIndex([long, np.array([[1000.0, 1000.0], [1001.0, 1000.0]])], [0, 2], max_points=128)
    assert len(index) == 4 and index.owner.tolist() == [0, 0, 0, 1]
    assert index.points[1, 0, 0] == 127.0  # pieces share their end points
    points, valid, types = index.query(1000.0, 1000.0, 5.0)
    assert types.tolist() == [2] and valid.sum() == 2


def test_carry_forward_never_backward():
    raw = np.array([[1.0, 2.0, 3.0, 4.0]])
    # the first cell comes before any reliable value: unknown (0), not the later value 2
    np.testing.assert_array_equal(carry_forward(raw, np.array([[False, True, False, True]])), [[0.0, 2.0, 2.0, 4.0]])
    np.testing.assert_array_equal(carry_forward(raw, np.zeros((1, 4), bool), unknown=-1.0), [[-1.0] * 4])


def test_registry():
    assert available_readers() == ["argoverse1", "argoverse2", "interaction", "nuscenes", "scenarionet"]
    for name in available_readers():
        assert callable(get_reader(name).plan)
    with pytest.raises(ValueError, match="unknown source"):
        get_reader("waymo")
    with pytest.raises(ReaderError, match="does not exist"):
        plan_dataset("argoverse1", "/nonexistent/folder", "train")


def _loop_heading(xy, valid, min_distance=0.2):
    """Plain-loop restatement: direction from the latest earlier valid cell >= min_distance away,
    carried forward, 0 before the first one."""
    n, t = valid.shape
    out = np.zeros((n, t))
    for agent in range(n):
        last = 0.0
        for cell in range(t):
            if valid[agent, cell]:
                for earlier in range(cell - 1, -1, -1):
                    delta = xy[agent, cell] - xy[agent, earlier]
                    if valid[agent, earlier] and np.hypot(*delta) >= min_distance:
                        last = np.arctan2(delta[1], delta[0])
                        break
            out[agent, cell] = last
    return out


def _loop_velocity(xy, valid, time_step, max_gap):
    n, t = valid.shape
    out = np.zeros((n, t, 2))
    for agent in range(n):
        for cell in range(t):
            if valid[agent, cell]:
                for earlier in range(cell - 1, max(cell - max_gap, 0) - 1, -1):
                    if valid[agent, earlier]:
                        out[agent, cell] = (xy[agent, cell] - xy[agent, earlier]) / ((cell - earlier) * time_step)
                        break
    return out


def test_derived_channels_match_plain_loops_and_use_the_past_only():
    from rmp.scenario import heading_from_positions, velocity_from_positions

    rng = np.random.default_rng(0)
    xy = rng.normal(size=(12, 30, 2)).cumsum(axis=1) * 0.1  # slow random walks: many cells under 0.2 m
    valid = rng.random((12, 30)) > 0.15
    np.testing.assert_allclose(heading_from_positions(xy, valid), _loop_heading(xy, valid), atol=1e-12)
    for gap in (1, 3):
        np.testing.assert_allclose(velocity_from_positions(xy, valid, 0.5, gap), _loop_velocity(xy, valid, 0.5, gap), atol=1e-12)
    # changing cells from step 20 on never changes steps 0..19
    later = xy.copy()
    later[:, 20:] += rng.normal(size=(12, 10, 2)) * 30
    np.testing.assert_array_equal(heading_from_positions(later, valid)[:, :20], heading_from_positions(xy, valid)[:, :20])
    np.testing.assert_array_equal(velocity_from_positions(later, valid, 0.1)[:, :20], velocity_from_positions(xy, valid, 0.1)[:, :20])
