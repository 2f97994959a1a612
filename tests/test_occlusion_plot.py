"""The occlusion figure: shadow wedges, label placement, both methods drawn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rmp.data.cache import CacheConfig, write_cache
from rmp.occlusion import OcclusionConfig, boxes_overlap, label_cache
from rmp.plots.occlusion import place_labels, plot_occlusion, shadow_wedge, text_angle


def test_shadow_wedge_covers_what_the_box_hides() -> None:
    from matplotlib.path import Path as Outline

    box = np.array([10.0, 4.0, 0.5, 4.5, 1.8])
    wedge = Outline(shadow_wedge(box, reach=100.0))
    assert wedge.contains_point((25.0, 10.0))  # straight behind
    assert not wedge.contains_point((5.0, 2.0))  # in front
    assert not wedge.contains_point((25.0, -3.0)) and not wedge.contains_point((10.0, 12.0))  # beside
    # a box across the -pi / pi seam, behind the ego
    behind = Outline(shadow_wedge(np.array([-8.0, 0.0, np.pi / 2, 4.5, 1.8]), reach=100.0))
    assert behind.contains_point((-30.0, 0.5)) and not behind.contains_point((30.0, 0.0))


def test_labels_do_not_overlap_in_a_crowd() -> None:
    rng = np.random.default_rng(3)
    pedestrians = np.column_stack([rng.uniform(18, 21, 14), rng.uniform(-2, 2, 14), np.zeros(14), np.full(14, 0.5), np.full(14, 0.5)])
    cars = np.array([[15.0, 0.0, 0.0, 4.5, 1.8], [24.0, 3.0, 1.2, 4.5, 1.8], [20.0, -5.0, 0.3, 4.5, 1.8]])
    boxes = np.concatenate([pedestrians, cars])
    sizes = np.full((len(boxes), 2), 1.3)
    inside = np.array([False] * 14 + [True] * 3)
    positions, moved = place_labels(boxes[:, :2], sizes, boxes, (-10.0, 50.0, -35.0, 35.0), inside=inside)
    assert moved.tolist() == (~inside).tolist()
    labels = np.column_stack([positions, np.zeros(len(boxes)), sizes])[moved]
    clash = boxes_overlap(labels[:, None], labels[None, :])
    np.fill_diagonal(clash, False)
    assert not clash.any()
    assert not boxes_overlap(labels[:, None], boxes[None, :]).any()  # no label covers a box
    assert (np.hypot(*(positions - boxes[:, :2])[moved].T) < 12.0).all()  # and each stays near its agent


def test_text_angle_stays_upright() -> None:
    assert [text_angle(np.radians(a)) for a in (0.0, 45.0, 135.0, -135.0, 180.0, 90.0, -90.0)] == pytest.approx(
        [0.0, 45.0, -45.0, 45.0, 0.0, 90.0, 90.0]
    )


@pytest.mark.parametrize("method", ["geometry", "grid"])
def test_plot_both_methods(tmp_path: Path, method: str) -> None:
    from test_occlusion import convert_seed

    folder = tmp_path / "cache"
    write_cache(
        folder, [2], convert_seed, source="synthetic", split="train", time_step=0.1,
        history_steps=3, future_steps=2, config=CacheConfig(max_agents=16, max_polylines=4), progress=False,
    )
    label_cache(folder)
    out = plot_occlusion(folder, 0, 1, tmp_path / f"{method}.png", OcclusionConfig(method=method))
    assert out.exists() and out.stat().st_size > 10_000
