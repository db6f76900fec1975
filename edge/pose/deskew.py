"""Per-point LiDAR deskew: every point moved into the site frame with the pose at its own firing
time, so a sweep taken while driving is not smeared by the vehicle's motion."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from edge.pose.track import Poses, PoseTrack
from edge.rig import Mount

#: poses are evaluated on a grid this fine (ns) and shared by the points that fall in one cell;
#: at 1.5 m/s a 1 ms step moves the vehicle 1.5 mm.
POSE_STEP_NS = 1_000_000


def lidar_to_site(
    xyz_lidar: np.ndarray, t_ns: np.ndarray, track: PoseTrack, lidar: Mount
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR-frame points (N, 3) fired at ``t_ns`` (N,) -> (site points (N, 3), the LiDAR origin in
    the site frame at each point's firing (N, 3), valid (N,) where a pose was available)."""
    site, origin, valid, _ = deskew(xyz_lidar, t_ns, track, lidar)
    return site, origin, valid


def deskew(
    xyz_lidar: np.ndarray, t_ns: np.ndarray, track: PoseTrack, lidar: Mount,
    also_at_ns: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Poses | None]:
    """lidar_to_site, and the pose at ``also_at_ns`` from the same pose query where that time
    lies within the span of the grid times queried (so the query, and every pose it gives, is
    what it would be without it); else None (ask ``track.at`` for it)."""
    if len(t_ns) == 0:
        empty = np.zeros((0, 3))
        return empty, empty, np.zeros(0, bool), None
    t0 = int(t_ns[0])
    cell = (np.asarray(t_ns, np.int64) - t0) // POSE_STEP_NS
    # the distinct grid cells (sorted) and each point's: a dense map over the few cells a
    # rotation spans (np.unique's result, without its sort)
    lo, hi = int(cell.min()), int(cell.max())
    if hi - lo < 1 << 20:
        present = np.zeros(hi - lo + 1, bool)
        present[cell - lo] = True
        cells = np.flatnonzero(present) + lo
        lookup = np.empty(hi - lo + 1, np.int64)
        lookup[cells - lo] = np.arange(len(cells))
        inverse = lookup[cell - lo]
    else:
        cells, inverse = np.unique(cell, return_inverse=True)
    times = t0 + cells * POSE_STEP_NS + POSE_STEP_NS // 2
    extra = also_at_ns is not None and int(times[0]) <= also_at_ns <= int(times[-1])
    poses = track.at(np.append(times, also_at_ns) if extra else times)
    at_extra = None
    if extra:
        at_extra = _take(poses, slice(len(times), None))
        poses = _take(poses, slice(0, len(times)))
    # one transform per grid cell, LiDAR frame -> site: R_site_base R_base_lidar and the
    # LiDAR origin R_site_base t_base_lidar + p_site_base, gathered once per point
    R_base_lidar = lidar.rotation()
    t_base_lidar = np.asarray(lidar.xyz, float)
    R_site_lidar = poses.R_site_base @ R_base_lidar
    origin_site = np.einsum("kij,j->ki", poses.R_site_base, t_base_lidar) + poses.p_site_base
    R = np.take(R_site_lidar.reshape(-1, 9), inverse, axis=0).reshape(-1, 3, 3)
    origin = np.take(origin_site, inverse, axis=0)
    site = np.einsum("nij,nj->ni", R, np.asarray(xyz_lidar, float)) + origin
    return site, origin, np.take(poses.valid, inverse), at_extra


def _take(poses: Poses, sel: slice) -> Poses:
    """The poses of a slice of the query times (every field is a per-time array)."""
    return Poses(**{f.name: getattr(poses, f.name)[sel] for f in fields(poses)})
