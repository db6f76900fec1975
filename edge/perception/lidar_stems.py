"""LiDAR-only stem finding: stems from the breast-height slice alone, for runs without a camera.

Points of a window of deskewed scans (site ENU) are reduced to those 1.0-1.6 m above the local
ground, clustered in the horizontal plane (connected components at ``link_m``), and a cluster is a
stem when it passes shape and verticality checks:

- size: enough points, and a horizontal extent a stem of at most ``max_dbh_m`` can have;
- an arc: an algebraic (Kasa) circle fits it with a residual small against its radius, the radius
  is plausible, and the centre lies beyond the points as seen from the sensor (a convex stem
  shows its near side); leafy undergrowth scatters and fails this;
- vertical: the cluster leans at most ``max_lean_deg`` (the least-squares drift of its points
  with height, taken where it fits the points to one circle better than the vertical does: a
  leaning stem's rings at different heights are offset along the lean, which would smear the
  band's arc), and the upper and lower halves of the upright points are centred within
  ``max_lean_offset_m`` of each other; a cluster spanning less than ``min_height_span_m`` of
  height (one ring: undergrowth hides the rest of the band) has neither to test and is left to
  the column check;
- a column: the circle's inside is empty (as inventory tools check), and most points of the
  column (0.8-1.9 m) near the leaning axis lie on its surface (allowing for about 3 degrees of
  lean error and taper) over at least ``min_column_span_m`` of height; a fragment of foliage
  that happens to fit an arc does not continue up and down as a stem does. Where points lie
  inside the band's Kasa circle, the geometric least-squares circle of the column's points is
  tested instead if its radius is larger: on a noisy partial arc Kasa's radius runs small
  (1-2 cm at 4.5-6 cm of range noise), which puts a stem's own noise "inside". A smaller
  geometric radius (a blob of foliage, whose Kasa circle already runs through it) is no reason
  to test again.

A cluster too wide for a stem (undergrowth against a stem links its leaves to the bark) is
linked again at ``clutter_link_m`` and each part checked the same way (rejections counted as
``split_<reason>``); a stem found so is marked ``cluttered``, and its readings book the budget's
clutter stage (edge.measure.uncertainty) for the foliage the split leaves with the bark.

Each accepted stem is handed to measurement with the points of its column (0.3-2.5 m above
ground, around the leaning axis) so the breast-height band and its neighbouring slices can be
fitted. Rejections are counted by reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from edge.components import link_components
from edge.kasa import kasa_circle

#: Gauss-Newton steps of the column check's geometric circle (from the band's Kasa circle)
GEOMETRIC_ITERATIONS = 5


@dataclass(frozen=True)
class LidarStemConfig:
    band_low_m: float = 1.0
    band_high_m: float = 1.6
    column_low_m: float = 0.3
    column_high_m: float = 2.5
    link_m: float = 0.08
    clutter_link_m: float = 0.04  # a too-wide cluster is split at this link (0: never)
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
    max_lean_deg: float = 25.0  # stems leaning further are rejected as not vertical
    lean_rms_ratio: float = 0.8  # the lean is taken where it cuts the circle's rms to this
    max_range_m: float = 25.0
    column_check_low_m: float = 0.8
    column_check_high_m: float = 1.9
    min_column_span_m: float = 0.5
    max_inside_fraction: float = 0.02  # points well inside the circle: a stem has none
    min_column_inliers: float = 0.62  # fraction of the column's footprint points on the surface
    lean_tolerance: float = 0.05  # m of allowed surface offset per m away from 1.3 m


@dataclass(frozen=True)
class StemCandidate:
    """A stem found in a window: its approximate centre (site EN m, at the band points' median
    height) and radius (m), its ground height (m), its column's points and its lean (dx/dz,
    dy/dz; zero where the vertical fitted as well)."""

    east_m: float
    north_m: float
    radius_m: float
    ground_z: float
    index: np.ndarray  # indices into the window's points of the column around the stem
    lean: tuple[float, float] = (0.0, 0.0)
    cluttered: bool = False  # split out of a cluster too wide for a stem (foliage touching it)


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
        parts = [(members, reason, "")]
        if reason == "too_wide" and c.clutter_link_m > 0:
            # undergrowth against a stem links its foliage to the bark at link_m: the stem may
            # be a part of its own at a shorter link (its rejections counted as "split_...")
            rejections[reason] += 1
            parts = [(part, _check(xyz[part], sensor_xyz[part], c), "split_")
                     for part in _split(xyz[members, :2], members, c)]
        for part, reason, prefix in parts:
            if isinstance(reason, str):
                rejections[prefix + reason] += 1
                continue
            if column_xy is None:
                column_xy = xyz[column_idx, 0], xyz[column_idx, 1]
            stem = _column_stem(xyz, h, ground_z, part, column_idx, column_xy, reason, c,
                                rejections, prefix)
            if stem is not None:
                found.append(stem)
    rejections["small_cluster"] += int(np.sum(sizes < c.min_points))
    return found


def _split(xy: np.ndarray, members: np.ndarray, c: LidarStemConfig) -> list[np.ndarray]:
    """The parts of a too-wide cluster (points xy (N, 2) m, window indices ``members``) linked
    at ``clutter_link_m`` that have enough points for a stem."""
    n_comp, labels = link_components(xy, c.clutter_link_m)
    sizes = np.bincount(labels, minlength=n_comp)
    return [members[labels == k] for k in np.flatnonzero(sizes >= c.min_points)]


def _column_stem(
    xyz: np.ndarray, h: np.ndarray, ground_z: np.ndarray, members: np.ndarray,
    column_idx: np.ndarray, column_xy: tuple[np.ndarray, np.ndarray],
    circle: tuple[float, float, float, tuple[float, float], float], c: LidarStemConfig,
    rejections: Counter[str], prefix: str = "",
) -> StemCandidate | None:
    """The stem of a band cluster (window indices ``members``) whose circle ``circle`` (_check)
    passed, if its column passes too (else the reason, after ``prefix``, is counted and None
    returned); a prefix marks a part of a split cluster, and the stem cluttered."""
    cx, cy, r, lean, z_mid = circle
    # the column's points within r + 15 cm of the axis (squared distances, as a k-d tree's
    # ball query compares them; a handful of stems per window needs no tree)
    reach = r + 0.15
    ax, ay = cx, cy
    if lean != (0.0, 0.0):
        dz = xyz[column_idx, 2] - z_mid
        ax, ay = cx + lean[0] * dz, cy + lean[1] * dz
    near = column_idx[(column_xy[0] - ax) ** 2 + (column_xy[1] - ay) ** 2 <= reach * reach]
    column, surface = _column_reason(xyz[near], h[near], (cx, cy, r, z_mid), lean, c)
    if column is not None:
        rejections[prefix + column] += 1
        return None
    if lean != (0.0, 0.0):  # measured again over the column's surface: twice the band's span
        lean = _drift(surface[:, :2], surface[:, 2] - z_mid)
    # a band point's ground is known (np.median: np.nanmedian's value, without its NaN scan)
    return StemCandidate(cx, cy, r, float(np.median(ground_z[members])), np.sort(near), lean,
                         cluttered=bool(prefix))


def _column_reason(
    pts: np.ndarray, h: np.ndarray, circle: tuple[float, float, float, float],
    lean: tuple[float, float], c: LidarStemConfig,
) -> tuple[str | None, np.ndarray]:
    """The column check of the circle (cx, cy, r, z: centre and radius m at height z m) on
    the leaning axis: the rejection reason (None where it passes) and the points on the
    surface. A circle whose inside is not empty is tested again as the geometric circle of the
    column's points where that is larger (see the module doc)."""
    cx, cy, r, z_mid = circle
    near = (h >= c.column_check_low_m) & (h <= c.column_check_high_m)
    pts, h = pts[near], h[near]
    dz = pts[:, 2] - z_mid
    upright = pts[:, :2] - dz[:, None] * np.array(lean)
    tolerance = c.noise_factor * c.noise_m + c.lean_tolerance * np.abs(h - 1.3)
    off = np.hypot(upright[:, 0] - cx, upright[:, 1] - cy) - r
    inside = np.mean(off < -tolerance) > c.max_inside_fraction
    if inside:
        gx, gy, gr = _geometric_circle(upright, (cx, cy, r))
        if gr > r:  # Kasa's radius ran small, as noise on a partial arc makes it
            off = np.hypot(upright[:, 0] - gx, upright[:, 1] - gy) - gr
            inside = np.mean(off < -tolerance) > c.max_inside_fraction
    on_surface = np.abs(off) <= tolerance
    if inside:
        return "inner_circle_not_empty", pts[on_surface]
    if on_surface.mean() < c.min_column_inliers or np.ptp(h[on_surface]) < c.min_column_span_m:
        return "not_a_column", pts[on_surface]
    return None, pts[on_surface]


def _geometric_circle(xy: np.ndarray, start: tuple[float, float, float],
                      iterations: int = GEOMETRIC_ITERATIONS) -> tuple[float, float, float]:
    """The circle (cx, cy, r m) nearest points xy (N, 2) m in the geometric sense (least squares
    of their radial distances), by Gauss-Newton from ``start``; ``start`` where the steps do not
    give a finite circle of positive radius (fewer than three points, collinear points)."""
    p = np.array(start, dtype=float)
    if len(xy) < 3 or not np.all(np.isfinite(p)):
        return start
    for _ in range(iterations):
        d = xy - p[:2]
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        jac = np.column_stack([-d / dist[:, None], -np.ones(len(xy))])
        try:
            p -= np.linalg.solve(jac.T @ jac, jac.T @ (dist - p[2]))
        except np.linalg.LinAlgError:
            return start
    if not (np.all(np.isfinite(p)) and p[2] > 0):
        return start
    return float(p[0]), float(p[1]), float(p[2])


def _drift(xy: np.ndarray, dz: np.ndarray) -> tuple[float, float]:
    """The least-squares drift (dx/dz, dy/dz) of points xy (N, 2) m with height dz (N,) m."""
    dz = dz - dz.mean()
    lean = (dz @ (xy - xy.mean(axis=0))) / max(float(dz @ dz), 1e-12)
    return (float(lean[0]), float(lean[1])) if np.all(np.isfinite(lean)) else (0.0, 0.0)


def _upright(xy: np.ndarray, z: np.ndarray, c: LidarStemConfig
              ) -> tuple[np.ndarray, tuple[float, float], tuple[float, float, float, float]]:
    """The cluster's points moved onto a vertical axis at their median height, the lean
    (dx/dz, dy/dz) that did it, and their Kasa circle. The lean is the least-squares drift of
    the points with height, taken only where it brings them closer to one circle (rms cut to
    ``lean_rms_ratio``): a stem seen partly occluded drifts with height too, without leaning."""
    circle = kasa_circle(xy)
    dz = z - float(np.median(z))
    lean = _drift(xy, dz)
    if lean == (0.0, 0.0):
        return xy, lean, circle
    upright = xy - dz[:, None] * np.array(lean)
    leaned = kasa_circle(upright)
    if leaned[3] < c.lean_rms_ratio * circle[3]:
        return upright, lean, leaned
    return xy, (0.0, 0.0), circle


def _check(
    pts: np.ndarray, sensors: np.ndarray, c: LidarStemConfig
) -> str | tuple[float, float, float, tuple[float, float], float]:
    """A band cluster's rejection reason, or its circle (cx, cy, r m at the points' median
    height), lean (dx/dz, dy/dz) and that height (m)."""
    xy = pts[:, :2]
    centroid = xy.mean(axis=0)
    if np.max(np.hypot(*(xy - centroid).T)) > c.max_dbh_m / 2 + 0.05:
        return "too_wide"
    z = pts[:, 2]
    # one ring (the rest of the band hidden, as undergrowth does): no lean or halves to test,
    # the column check decides
    one_ring = np.ptp(z) < c.min_height_span_m
    if one_ring:
        lean, (cx, cy, r, rms) = (0.0, 0.0), kasa_circle(xy)
    else:
        xy, lean, (cx, cy, r, rms) = _upright(xy, z, c)
    if np.hypot(*lean) > np.tan(np.deg2rad(c.max_lean_deg)):
        return "not_vertical"
    centroid = xy.mean(axis=0)
    if not (c.min_radius_m <= r <= c.max_radius_m):
        return "radius_implausible"
    if rms > min(max(c.max_residual_ratio * r, c.noise_factor * c.noise_m), c.max_residual_m):
        return "not_an_arc"
    z_med = float(np.median(z))
    low, high = z <= z_med, z > z_med
    if not one_ring and low.any() and high.any():
        wander = np.hypot(*(xy[low].mean(axis=0) - xy[high].mean(axis=0)))
        if wander > c.max_lean_offset_m + c.lean_radius_ratio * r:
            return "not_vertical"
    # the centre must lie behind the visible surface, seen from the sensor
    sensor = sensors[:, :2].mean(axis=0)
    to_centre = np.array([cx, cy]) - sensor
    to_points = centroid - sensor
    if np.linalg.norm(to_centre) < np.linalg.norm(to_points):
        return "concave_arc"
    return cx, cy, r, lean, z_med
