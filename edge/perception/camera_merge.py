"""The two candidate sources of a window with a camera frame, merged: which LiDAR-only stem
candidates (``edge.perception.lidar_stems``) stay beside the camera's
(``edge.perception.association``), by what the camera can see (``in_view``).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from edge.perception.association import AssociationConfig, CameraCandidate
from edge.perception.projection import CameraView, project

__all__ = ["in_view", "lidar_outside_camera"]


def in_view(view: CameraView, xyz_site: np.ndarray, config: AssociationConfig) -> np.ndarray:
    """(N,) bool: site points the camera sees inside its image, at least ``view_border_px`` from
    the edges, at a depth between ``min_depth_m`` and ``max_depth_m``."""
    p = view.to_camera(np.atleast_2d(xyz_site))
    uv, valid = project(p, view.calibration, config.min_depth_m)
    b = config.view_border_px
    c = view.calibration
    return (
        valid
        & (p[:, 2] <= config.max_depth_m)
        & (uv[:, 0] >= b)
        & (uv[:, 0] < c.width - b)
        & (uv[:, 1] >= b)
        & (uv[:, 1] < c.height - b)
    )


def lidar_outside_camera(
    view: CameraView,
    camera: list[CameraCandidate],
    lidar: list,
    config: AssociationConfig,
    *,
    keep_in_view: bool,
    counters: Counter[str],
) -> list:
    """The LiDAR-only candidates (``edge.perception.lidar_stems.StemCandidate``) a window with a
    camera frame keeps beside its camera candidates: those the camera cannot see (outside the
    image or beyond ``max_depth_m``), and with ``keep_in_view`` also those in view that no
    detection selected. One that a camera candidate already covers (centres closer than the
    larger radius plus 5 cm) is always dropped. Counted: ``lidar_in_view_matched``,
    ``lidar_in_view_kept``, ``lidar_in_view_dropped``, ``lidar_out_of_view``."""
    if not lidar:
        return []
    centres = np.array([[s.east_m, s.north_m, s.ground_z + 1.3] for s in lidar])
    seen = in_view(view, centres, config)
    kept = []
    for s, visible in zip(lidar, seen, strict=True):
        covered = any(
            np.hypot(s.east_m - o.east_m, s.north_m - o.north_m)
            < max(s.radius_m, o.radius_m) + 0.05
            for o in camera
        )
        if covered:
            counters["lidar_in_view_matched"] += 1
        elif not visible:
            counters["lidar_out_of_view"] += 1
            kept.append(s)
        elif keep_in_view:
            counters["lidar_in_view_kept"] += 1
            kept.append(s)
        else:
            counters["lidar_in_view_dropped"] += 1
    return kept
