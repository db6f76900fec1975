"""Camera geometry for the association: a frame's camera pose in the site frame and the
projection of optical-frame points into its pixels (OpenCV's pinhole model with distortion
``[k1, k2, p1, p2, k3]``; pixel (u, v) covers [u, u+1) x [v, v+1), so OpenCV's pixel centre
(i, j) is at (i + 0.5, j + 0.5) here). Frames: site ENU metres; optical x right, y down, z
forward (CONTRACT)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.messages import CameraCalibration

__all__ = ["CameraView", "project"]


@dataclass(frozen=True)
class CameraView:
    """One frame's camera: ``R_cam_site`` (3, 3) maps site vectors into the optical frame,
    ``centre`` (3,) is the camera centre in the site frame (m), ``t_ns`` the exposure middle."""

    t_ns: int
    R_cam_site: np.ndarray
    centre: np.ndarray
    calibration: CameraCalibration

    @classmethod
    def from_poses(
        cls,
        t_ns: int,
        R_site_base: np.ndarray,
        p_site_base: np.ndarray,
        R_base_cam: np.ndarray,
        t_base_cam: np.ndarray,
        calibration: CameraCalibration,
    ) -> CameraView:
        """Compose the base pose in the site frame with the camera mount in the base frame."""
        R_site_cam = R_site_base @ R_base_cam
        centre = R_site_base @ np.asarray(t_base_cam, float) + p_site_base
        return cls(int(t_ns), R_site_cam.T, centre, calibration)

    def to_camera(self, xyz_site: np.ndarray) -> np.ndarray:
        """Site points (N, 3) -> optical-frame points (N, 3), metres."""
        return (np.asarray(xyz_site, float) - self.centre) @ self.R_cam_site.T


def project(p_cam: np.ndarray, calib: CameraCalibration, min_depth_m: float = 0.1
            ) -> tuple[np.ndarray, np.ndarray]:
    """Optical-frame points (N, 3) -> (pixel coordinates (N, 2) in the continuous convention,
    valid (N,)): in front of the camera by ``min_depth_m`` and inside the image (where OpenCV's
    distortion polynomial is used only within the normalised radius of the image corners, 5 %
    widened, so points far outside the field of view cannot fold back into it)."""
    p = np.asarray(p_cam, float)
    z = p[:, 2]
    front = z > min_depth_m
    zs = np.where(front, z, 1.0)
    x, y = p[:, 0] / zs, p[:, 1] / zs
    r2 = x * x + y * y
    corner = max(
        np.hypot(cx / calib.fx, cy / calib.fy)
        for cx in (calib.cx, calib.width - calib.cx)
        for cy in (calib.cy, calib.height - calib.cy)
    )
    inside_lens = r2 <= (1.05 * corner) ** 2
    k1, k2, p1, p2, k3 = calib.dist
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([calib.fx * xd + calib.cx + 0.5, calib.fy * yd + calib.cy + 0.5], axis=1)
    valid = (
        front
        & inside_lens
        & (uv[:, 0] >= 0)
        & (uv[:, 0] < calib.width)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] < calib.height)
    )
    return uv, valid
