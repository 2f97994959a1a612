"""Assertions the reader tests share: cache round trips and map geometry."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from rmp.data.cache import ScenarioCache, write_cache
from rmp.scenario import HEADING, X, Y, Scenario, denormalize, wrap_angle


def segment_distance(points: np.ndarray, polylines: Sequence[np.ndarray]) -> np.ndarray:
    """Distance (m) of each [K, 2] point to the nearest segment (or point) of ``polylines``."""
    best = np.full(len(points), np.inf)
    for line in polylines:
        line = np.asarray(line, dtype=np.float64)[:, :2]
        if len(line) == 1:
            best = np.minimum(best, np.linalg.norm(points - line[0], axis=1))
            continue
        a, b = line[:-1], line[1:]
        ab = b - a
        denom = np.maximum((ab**2).sum(axis=1), 1e-12)
        t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / denom[None], 0.0, 1.0)
        nearest = a[None] + t[..., None] * ab[None]
        best = np.minimum(best, np.linalg.norm(points[:, None] - nearest, axis=-1).min(axis=1))
    return best


def map_lines(scenario: Scenario) -> list[np.ndarray]:
    return [pts[ok].astype(np.float64) for pts, ok in zip(scenario.map_points, scenario.map_valid) if ok.any()]


def round_trip(
    tmp: Path, items: list[Any], convert: Callable, scenario: Scenario, *, source: str, split: str = "train"
) -> Scenario:
    """Write ``items`` into a cache, read row 0 back, undo the scene frame and compare with ``scenario``."""
    summary = write_cache(
        tmp, items, convert, source=source, split=split, time_step=scenario.time_step,
        history_steps=scenario.history_steps, future_steps=scenario.future_steps, progress=False,
    )
    assert summary.count == len(items) and not summary.skipped, summary.skipped
    cache = ScenarioCache(tmp)
    back = denormalize(cache.scenario(0))
    assert back.scenario_id == str(scenario.scenario_id)  # ids are stored whole
    index = {str(t): k for k, t in enumerate(scenario.track_ids)}
    for k, track_id in enumerate(back.track_ids):
        original = index[str(track_id)]
        np.testing.assert_array_equal(back.valid[k], scenario.valid[original])
        ok = back.valid[k]
        np.testing.assert_allclose(back.states[k, ok][:, [X, Y]], scenario.states[original, ok][:, [X, Y]], atol=2e-3)
        dh = wrap_angle(back.states[k, ok, HEADING] - scenario.states[original, ok, HEADING])
        np.testing.assert_allclose(dh, 0.0, atol=1e-4)
        assert back.agent_type[k] == scenario.agent_type[original]
        assert back.scored[k] == scenario.scored[original]
    assert back.track_ids[back.focal_index] == scenario.track_ids[scenario.focal_index]
    assert back.track_ids[back.ego_index] == scenario.track_ids[scenario.ego_index]
    if scenario.map_valid.any():
        points = np.concatenate(map_lines(back))
        assert segment_distance(points, map_lines(scenario)).max() < 0.02
    return back
