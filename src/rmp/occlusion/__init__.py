"""Visibility labels: which agents the ego can see at each step.

An agent is VISIBLE at a step when some part of its outline is in line of sight from the ego's centre
and inside the field of view, OCCLUDED when its box overlaps the field of view but every line of
sight to its outline there crosses another agent's box, and OUT_OF_VIEW when its box does not
overlap the field of view (positive area). The field of view is the ego-centred rectangle of
``OcclusionConfig``: ``behind`` / ``ahead`` along the ego's heading, ``side`` to each side. Invalid
cells are UNKNOWN (``rmp.scenario.Visibility``); the ego itself is VISIBLE.

What blocks a line of sight:

* the interior of another valid agent's box (a line that only grazes a box's edge or corner is not
  blocked);
* never the ego's own box;
* never a box that overlaps the ego's box (positive area): its agent is VISIBLE when it is in the
  field of view. Such overlaps are data artefacts (a stopped car merged with the ego, a size that is
  too large) or contact; as walls they would hide a whole quadrant, or everything when they contain
  the sensor.

Two methods (``OcclusionConfig.method``), the same rules, one module each:

* ``"geometry"`` (default, ``rmp.occlusion.geometry``): exact line of sight, one ray through the
  middle of every interval between critical angles;
* ``"grid"`` (``rmp.occlusion.grid``): the reference's semantics (Itkina et al., ICRA 2022), rays
  traced through a bird's-eye occupancy grid; for the reference's labels or figures of the grid.

``rmp.occlusion.labelling`` labels a scene or a whole cache and holds ``rmp label-occlusion``; with
``observers`` V > 1 each window is also labelled from other vehicles (``label_row_views``).
Labels depend only on relative geometry, so they are the same in any frame (source or scene).
"""

from rmp.occlusion.geometry import (
    METHODS,
    OCCLUDED,
    OUT_OF_VIEW,
    UNKNOWN,
    VISIBLE,
    OcclusionConfig,
    box_corners,
    box_sizes,
    boxes_overlap,
    line_of_sight,
    view_distance,
)
from rmp.occlusion.grid import OcclusionGrids, RayTable, ray_table, traverse_ray
from rmp.occlusion.labelling import (
    OBSERVERS,
    OcclusionSummary,
    add_arguments,
    add_config_arguments,
    choose_ego,
    config_from_args,
    label_cache,
    label_command,
    label_row,
    label_row_views,
    label_scenario,
    label_visibility,
    occlusion_grids,
    recording_observer,
    run,
    scenario_rng,
    views_rng,
)

__all__ = [
    "METHODS", "OBSERVERS", "OCCLUDED", "OUT_OF_VIEW", "UNKNOWN", "VISIBLE", "OcclusionConfig", "OcclusionGrids",
    "OcclusionSummary", "RayTable", "add_arguments", "add_config_arguments", "box_corners", "box_sizes",
    "boxes_overlap", "choose_ego", "config_from_args", "label_cache", "label_command", "label_row", "label_row_views",
    "label_scenario", "label_visibility", "line_of_sight", "occlusion_grids", "ray_table", "recording_observer", "run",
    "scenario_rng", "traverse_ray", "view_distance", "views_rng",
]  # fmt: skip
