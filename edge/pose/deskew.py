"""Per-point LiDAR deskew: every point moved into the site frame with the pose at its own firing
time, so a sweep taken while driving is not smeared by the vehicle's motion."""

from __future__ import annotations

import numpy as np

from edge.pose.track import PoseTrack
from edge.rig import Mount

#: poses are evaluated on a grid this fine (ns) and shared by the points that fall in one cell;
#: at 1.5 m/s a 1 ms step moves the vehicle 1.5 mm.
POSE_STEP_NS = 1_000_000


def lidar_to_site(
    xyz_lidar: np.ndarray, t_ns: np.ndarray, track: PoseTrack, lidar: Mount
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR-frame points (N, 3) fired at ``t_ns`` (N,) -> (site points (N, 3), the LiDAR origin in
    the site frame at each point's firing (N, 3), valid (N,) where a pose was available)."""
    if len(t_ns) == 0:
        empty = np.zeros((0, 3))
        return empty, empty, np.zeros(0, bool)
    cell = (np.asarray(t_ns, np.int64) - int(t_ns[0])) // POSE_STEP_NS
    cells, inverse = np.unique(cell, return_inverse=True)
    poses = track.at(int(t_ns[0]) + cells * POSE_STEP_NS + POSE_STEP_NS // 2)
    R_base_lidar = lidar.rotation()
    t_base_lidar = np.asarray(lidar.xyz, float)
    p_base = np.asarray(xyz_lidar, float) @ R_base_lidar.T + t_base_lidar
    R = poses.R_site_base[inverse]
    site = np.einsum("nij,nj->ni", R, p_base) + poses.p_site_base[inverse]
    origin_site = np.einsum("kij,j->ki", poses.R_site_base, t_base_lidar) + poses.p_site_base
    return site, origin_site[inverse], poses.valid[inverse]
