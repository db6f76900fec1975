"""LiDAR-only stem finding: stems from the breast-height slice alone, for runs without a camera.

Points of a window of deskewed scans (site ENU) are reduced to those 1.0-1.6 m above the local
ground, clustered in the horizontal plane (connected components at ``link_m``), and a cluster is a
stem when it passes shape and verticality checks:

- size: enough points, and a horizontal extent a stem of at most ``max_dbh_m`` can have;
- an arc: an algebraic (Kasa) circle fits it with a residual small against its radius, the radius
  is plausible, and the centre lies beyond the points as seen from the sensor (a convex stem
  shows its near side); leafy undergrowth scatters and fails this;
- vertical: the cluster spans at least ``min_height_span_m`` of height and its upper and lower
  halves are centred within ``max_lean_offset_m`` of each other;
- a column: the circle's inside is empty (as inventory tools check), and most points of the
  column (0.8-1.9 m) near the circle's footprint lie on its surface (allowing for about 3 degrees
  of lean and taper) over at least ``min_column_span_m`` of height; a fragment of foliage that
  happens to fit an arc does not continue up and down as a stem does.

Each accepted stem is handed to measurement with the points of its column (0.3-2.5 m above
ground) so the breast-height band and its neighbouring slices can be fitted. Rejections are
counted by reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from edge.components import link_components


@dataclass(frozen=True)
class LidarStemConfig:
    band_low_m: float = 1.0
    band_high_m: float = 1.6
    column_low_m: float = 0.3
    column_high_m: float = 2.5
    link_m: float = 0.08
    min_points: int = 12
    max_dbh_m: float = 0.9
    min_radius_m: float = 0.035
    max_radius_m: float = 0.5
    max_residual_ratio: float = 0.2  # circle residual RMS / radius ...
    noise_m: float = 0.03  # ... or this many times the range noise, whichever is larger ...
    noise_factor: float = 2.0
    max_residual_m: float = 0.08  # ... but never more than this
    min_height_span_m: float = 0.12
    max_lean_offset_m: float = 0.05  # between the upper and lower halves' centres, plus ...
    lean_radius_ratio: float = 0.5  # ... this fraction of the radius (partial arcs wander)
    max_range_m: float = 25.0
    column_check_low_m: float = 0.8
    column_check_high_m: float = 1.9
    min_column_span_m: float = 0.5
    max_inside_fraction: float = 0.02  # points well inside the circle: a stem has none
    min_column_inliers: float = 0.62  # fraction of the column's footprint points on the surface
    lean_tolerance: float = 0.05  # m of allowed surface offset per m away from 1.3 m


@dataclass(frozen=True)
class StemCandidate:
    """A stem found in a window: its approximate centre and radius, and its column's points."""

    east_m: float
    north_m: float
    radius_m: float
    ground_z: float
    index: np.ndarray  # indices into the window's points of the column around the stem


def kasa_circle(xy: np.ndarray) -> tuple[float, float, float, float]:
    """Algebraic least-squares circle: (centre x, centre y, radius, residual RMS), metres."""
    x, y = xy[:, 0], xy[:, 1]
    mx, my = x.mean(), y.mean()
    u, v = x - mx, y - my
    A = np.stack([u, v, np.ones_like(u)], axis=1)
    b = u * u + v * v
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    r = float(np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0)))
    residual = np.hypot(u - cx, v - cy) - r
    return float(cx + mx), float(cy + my), r, float(np.sqrt(np.mean(residual**2)))


def find_stems(
    xyz: np.ndarray,
    sensor_xyz: np.ndarray,
    ground_z: np.ndarray,
    config: LidarStemConfig,
    rejections: Counter[str],
) -> list[StemCandidate]:
    """Stems in one window. ``xyz`` and ``sensor_xyz`` (N, 3) site ENU; ``ground_z`` (N,) the
    ground height under each point (NaN where unknown). ``rejections`` counts by reason."""
    c = config
    h = xyz[:, 2] - ground_z
    band = np.flatnonzero((h >= c.band_low_m) & (h <= c.band_high_m))
    horizontal_range = np.hypot(*(xyz[band, :2] - sensor_xyz[band, :2]).T)
    band = band[horizontal_range <= c.max_range_m]
    if len(band) < c.min_points:
        return []
    n_comp, labels = link_components(xyz[band, :2], c.link_m)
    sizes = np.bincount(labels, minlength=n_comp)
    order = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    column_idx = np.flatnonzero((h >= c.column_low_m) & (h <= c.column_high_m))
    column_xy: tuple[np.ndarray, np.ndarray] | None = None
    found: list[StemCandidate] = []
    for comp in np.flatnonzero(sizes >= c.min_points):
        members = band[order[starts[comp] : starts[comp + 1]]]
        reason = _check(xyz[members], sensor_xyz[members], c)
        if isinstance(reason, str):
            rejections[reason] += 1
            continue
        cx, cy, r = reason
        if column_xy is None:
            column_xy = xyz[column_idx, 0], xyz[column_idx, 1]
        # the column's points within r + 15 cm of the centre (squared distances, as a k-d
        # tree's ball query compares them; a handful of stems per window needs no tree)
        reach = r + 0.15
        near = column_idx[(column_xy[0] - cx) ** 2 + (column_xy[1] - cy) ** 2 <= reach * reach]
        column = _column_reason(xyz[near], h[near], cx, cy, r, c)
        if column is not None:
            rejections[column] += 1
            continue
        # a band point's ground is known (np.median: np.nanmedian's value, without its NaN scan)
        found.append(StemCandidate(cx, cy, r, float(np.median(ground_z[members])), np.sort(near)))
    rejections["small_cluster"] += int(np.sum(sizes < c.min_points))
    return found


def _column_reason(
    pts: np.ndarray, h: np.ndarray, cx: float, cy: float, r: float, c: LidarStemConfig
) -> str | None:
    near = (h >= c.column_check_low_m) & (h <= c.column_check_high_m)
    pts, h = pts[near], h[near]
    off = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
    tolerance = c.noise_factor * c.noise_m + c.lean_tolerance * np.abs(h - 1.3)
    on_surface = np.abs(off) <= tolerance
    if np.mean(off < -tolerance) > c.max_inside_fraction:
        return "inner_circle_not_empty"
    if on_surface.mean() < c.min_column_inliers or np.ptp(h[on_surface]) < c.min_column_span_m:
        return "not_a_column"
    return None


def _check(
    pts: np.ndarray, sensors: np.ndarray, c: LidarStemConfig
) -> str | tuple[float, float, float]:
    xy = pts[:, :2]
    centroid = xy.mean(axis=0)
    if np.max(np.hypot(*(xy - centroid).T)) > c.max_dbh_m / 2 + 0.05:
        return "too_wide"
    z = pts[:, 2]
    if np.ptp(z) < c.min_height_span_m:
        return "not_vertical"
    cx, cy, r, rms = kasa_circle(xy)
    if not (c.min_radius_m <= r <= c.max_radius_m):
        return "radius_implausible"
    if rms > min(max(c.max_residual_ratio * r, c.noise_factor * c.noise_m), c.max_residual_m):
        return "not_an_arc"
    z_med = np.median(z)
    low, high = z <= z_med, z > z_med
    if low.any() and high.any():
        lean = np.hypot(*(xy[low].mean(axis=0) - xy[high].mean(axis=0)))
        if lean > c.max_lean_offset_m + c.lean_radius_ratio * r:
            return "not_vertical"
    # the centre must lie behind the visible surface, seen from the sensor
    sensor = sensors[:, :2].mean(axis=0)
    to_centre = np.array([cx, cy]) - sensor
    to_points = centroid - sensor
    if np.linalg.norm(to_centre) < np.linalg.norm(to_points):
        return "concave_arc"
    return cx, cy, r
