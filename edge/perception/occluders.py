"""What stands between the LiDAR and a stem: the window's points in front of it, inside the cone
its silhouette subtends from each point's firing position.

A stem candidate carries only its column's points (within 15 cm of its surface), so a shrub half
a metre in front of it, which hides one side of its silhouette from some rings, is not among
them. The extreme-points diameter leaves out a ring whose silhouette edge has something in front
of it on the same laser (edge.measure.extreme); these are the points it checks. Frame: site ENU
m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MARGIN_RAD", "FrontPoints"]

#: the cone's margin beyond the silhouette (rad): the extreme points look three azimuth steps past
#: an edge (0.2 deg each at 600 rpm, 0.4 at 1200), and the finder's radius is a rough one
MARGIN_RAD = 0.03


@dataclass(frozen=True)
class FrontPoints:
    """A window's points at the measurement's heights: ``index`` (M,) their indices in the
    window, ``xy`` (M, 2) site EN m and ``sensor_xy`` (M, 2) the LiDAR's horizontal position at
    each one's firing."""

    index: np.ndarray
    xy: np.ndarray
    sensor_xy: np.ndarray

    @classmethod
    def of_window(cls, xyz: np.ndarray, sensor_xyz: np.ndarray, ground_z: np.ndarray,
                  low_m: float, high_m: float) -> FrontPoints:
        """The window's points (N, 3) whose height above their ground (N,) m lies in
        [low_m, high_m] (NaN ground: left out)."""
        h = xyz[:, 2] - ground_z
        index = np.flatnonzero((h >= low_m) & (h <= high_m))
        return cls(index, xyz[index, :2], sensor_xyz[index, :2])

    def in_front_of(self, centre_en: tuple[float, float], radius_m: float,
                    margin_rad: float = MARGIN_RAD) -> np.ndarray:
        """The window indices of the points nearer their sensor than a stem of ``radius_m``
        centred at ``centre_en`` by more than its radius, within its silhouette's half-angle
        plus ``margin_rad`` of its centre's bearing (both seen from each point's own firing)."""
        to_stem = np.asarray(centre_en, dtype=np.float64) - self.sensor_xy
        to_point = self.xy - self.sensor_xy
        d_stem = np.hypot(to_stem[:, 0], to_stem[:, 1])
        d_point = np.hypot(to_point[:, 0], to_point[:, 1])
        cross = to_stem[:, 0] * to_point[:, 1] - to_stem[:, 1] * to_point[:, 0]
        dot = (to_stem * to_point).sum(axis=1)
        half = np.arcsin(np.clip(radius_m / np.maximum(d_stem, 1e-9), 0.0, 1.0))
        front = (d_point < d_stem - radius_m) & (np.abs(np.arctan2(cross, dot)) < half + margin_rad)
        return self.index[front]
