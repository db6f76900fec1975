"""The extreme-points diameter (Wolk et al. 2026) made exact for a one-sided view.

Seen from one side, the extreme points of a stem's arc are the silhouette tangent points, so their
chord is shorter than the diameter (chord = D cos(theta) with sin(theta) = r / d). This module uses
the silhouette's angular half-width theta from the sensor and the range to the stem's front rho_f
instead: d = rho_f + r and r = d sin(theta) give r = rho_f sin(theta) / (1 - sin(theta)). For any
convex section the mean caliper width over view directions equals girth / pi (Cauchy), so this is
the natural one-view estimator of the tape DBH.

Per ring (one laser, one sweep) the two edge azimuths are quantised by the azimuth step (each edge
sample lies U(0, step) inside the true edge) and widened by the beam divergence (the return fires
while the beam still clips the stem: within [0, div/2] outside). Both are corrected on average and
their variance kept; they are common to all rings of one sweep (the lasers fire at the same
azimuths).
Frame: horizontal site EN metres; angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.measure.errors import MeasureError

__all__ = ["ExtremeEstimate", "extreme_points_diameter", "ring_labels"]


def ring_labels(xyz: np.ndarray, sensor_xyz: np.ndarray, gap_rad: float = 0.0044) -> np.ndarray:
    """(N,) int ring index per point from the beam elevation seen from its sensor position:
    sorted elevations split where consecutive ones differ by more than gap_rad."""
    v = xyz - sensor_xyz
    elev = np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1]))
    order = np.argsort(elev)
    breaks = np.concatenate([[0], (np.diff(elev[order]) > gap_rad).astype(int)])
    labels = np.empty(len(xyz), dtype=int)
    labels[order] = np.cumsum(breaks)
    return labels


@dataclass(frozen=True)
class ExtremeEstimate:
    """Extreme-points (silhouette) estimate of one stem section.

    radius_m and centre_en (site EN m) with their LiDAR-noise variances (m^2): var_radius and
    cov_centre (2x2), which include azimuth quantisation, beam divergence, angle and range noise.
    """

    radius_m: float
    var_radius: float
    centre_en: np.ndarray
    cov_centre: np.ndarray
    n_rings: int
    azimuth_step_rad: float
    half_width_rad: float
    front_range_m: float
    ring_radii_m: np.ndarray
    view_dir: np.ndarray  # unit vector sensor -> stem centre (EN)


def extreme_points_diameter(
    xy: np.ndarray,
    sensor_xy: np.ndarray,
    rings: np.ndarray,
    centre_guess: np.ndarray,
    *,
    range_sigma_m: float,
    angle_sigma_rad: float,
    beam_divergence_rad: float = 0.003,
    min_ring_points: int = 3,
    occluder_xy: np.ndarray | None = None,
) -> ExtremeEstimate:
    """Silhouette-based radius and centre from the stem's inlier points, ring by ring.

    xy, sensor_xy: (N, 2) site EN m; rings: (N,) ring labels; centre_guess: (2,) EN m (e.g. the
    circle fit's centre, only used to orient angles); occluder_xy: (M, 2) other points of the
    candidate (not the stem's): a ring whose silhouette edge has one of them in front of the stem
    within three azimuth steps is occluded there and left out. Raises MeasureError without a
    usable ring.
    """
    occ = np.zeros((0, 2)) if occluder_xy is None else np.asarray(occluder_xy, float)
    radii, centres, steps, halves, fronts, dists = [], [], [], [], [], []
    n_central: list[int] = []
    for ring in np.unique(rings):
        sel = rings == ring
        if sel.sum() < min_ring_points:
            continue
        s_k = sensor_xy[sel].mean(axis=0)
        v = xy[sel] - s_k
        c_dir = centre_guess - s_k
        c_dir = c_dir / max(np.linalg.norm(c_dir), 1e-9)
        az = np.arctan2(c_dir[0] * v[:, 1] - c_dir[1] * v[:, 0], v @ c_dir)
        az_sorted = np.sort(az)
        step = float(np.median(np.diff(az_sorted)))
        half = 0.5 * (az_sorted[-1] - az_sorted[0] + step - 0.5 * beam_divergence_rad)
        if not (0 < half < 1.2):
            continue
        bis = 0.5 * (az_sorted[-1] + az_sorted[0])
        s = np.sin(half)
        # each point's range at angle a from the bisector gives the centre distance d:
        # rho = d (cos a - sqrt(sin^2 theta - sin^2 a)); the median over the central 70 % of the
        # silhouette is unbiased by range noise (a minimum range is not)
        a = az - bis
        central = np.abs(a) < 0.7 * half
        if central.sum() < 2:
            continue
        rng = np.linalg.norm(v[central], axis=1)
        ac = a[central]
        d_i = rng / (np.cos(ac) - np.sqrt(np.maximum(s**2 - np.sin(ac) ** 2, 0.0)))
        d_k = float(np.median(d_i))
        rho_f = d_k * (1 - s)
        r = rho_f * s / (1 - s)
        if len(occ):
            vo = occ - s_k
            az_o = np.arctan2(c_dir[0] * vo[:, 1] - c_dir[1] * vo[:, 0], vo @ c_dir)
            front = np.linalg.norm(vo, axis=1) < rho_f - 3 * range_sigma_m
            lo, hi = az_sorted[0], az_sorted[-1]
            near_edge = ((az_o > lo - 3 * step) & (az_o < lo + step)) | (
                (az_o > hi - step) & (az_o < hi + 3 * step))
            if np.any(front & near_edge):
                continue
        ca, sa = np.cos(bis), np.sin(bis)
        u = np.array([c_dir[0] * ca - c_dir[1] * sa, c_dir[0] * sa + c_dir[1] * ca])
        radii.append(r)
        n_central.append(int(central.sum()))
        centres.append(s_k + (rho_f + r) * u)
        steps.append(step)
        halves.append(half)
        fronts.append(rho_f)
        dists.append(rho_f + r)
    if not radii:
        raise MeasureError("no ring with enough points for the extreme-points diameter")
    # a ring cut by an occluder or by the end of the stem sees a narrower silhouette, never a
    # wider one: drop rings narrower than the median by more than two azimuth steps
    halves_a = np.array(halves)
    full = halves_a >= np.median(halves_a) - 2 * np.median(steps) / 2
    radii, centres, steps, halves, fronts, dists, n_central = (
        [v for v, ok in zip(lst, full, strict=True) if ok]
        for lst in (radii, centres, steps, halves, fronts, dists, n_central)
    )
    n = len(radii)
    radii_a = np.array(radii)
    r = float(radii_a.mean())
    centre = np.mean(centres, axis=0)
    step = float(np.median(steps))
    half = float(np.mean(halves))
    rho_f = float(np.mean(fronts))
    d = float(np.mean(dists))
    s = np.sin(half)
    # per-edge azimuth variance: quantisation and divergence common to the rings, noise averages
    # the widening's distribution within [0, div/2] is not known: take the largest variance any
    # distribution on that interval can have, (div/2)^2 / 4
    var_edge = step**2 / 12 + (0.5 * beam_divergence_rad) ** 2 / 4 + angle_sigma_rad**2 / n
    var_half = var_edge / 2
    var_bis = var_edge / 2
    dr_dhalf = rho_f * np.cos(half) / (1 - s) ** 2
    dr_drho = s / (1 - s)
    var_rho = (np.pi / 2) * range_sigma_m**2 / sum(n_central)  # variance of a median
    var_r = dr_dhalf**2 * var_half + dr_drho**2 * var_rho
    var_along = (1 + dr_drho) ** 2 * var_rho + dr_dhalf**2 * var_half
    var_across = d**2 * var_bis
    u = (centre - sensor_xy.mean(axis=0))
    u = u / max(np.linalg.norm(u), 1e-9)
    perp = np.array([-u[1], u[0]])
    cov = var_along * np.outer(u, u) + var_across * np.outer(perp, perp)
    return ExtremeEstimate(
        radius_m=r,
        var_radius=float(var_r),
        centre_en=centre,
        cov_centre=cov,
        n_rings=n,
        azimuth_step_rad=step,
        half_width_rad=half,
        front_range_m=rho_f,
        ring_radii_m=radii_a,
        view_dir=u,
    )
