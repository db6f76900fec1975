"""The extreme-points diameter (Wolk et al. 2026) made exact for a one-sided view.

Seen from one side, the extreme points of a stem's arc are the silhouette tangent points, so their
chord is shorter than the diameter (chord = D cos(theta) with sin(theta) = r / d). This module uses
the silhouette's angular half-width theta from the sensor and the range to the stem's front rho_f
instead: d = rho_f + r and r = d sin(theta) give r = rho_f sin(theta) / (1 - sin(theta)). For any
convex section the mean caliper width over view directions equals girth / pi (Cauchy), so this is
the natural one-view estimator of the tape DBH.

Per ring (one laser in one sweep: a window of merged sweeps has a different sensor position per
sweep, so a ring is never taken across sweeps) the two edge azimuths are quantised by the azimuth
step (the outermost sample lies U(0, step) inside the edge) and widened by the beam footprint: a
return fires while any part of the footprint clips the stem, and the footprint's half-width at
range rho is w = (exit_width + divergence x rho) / 2 (VLP-16 datasheet: 12.7 mm at the window,
3.0 mrad), i.e. a half-angle w / rho. How much of that margin still gives a stem-like range is
not known from one return: where the background lies within the sensor's merge window the clipped
return is a mixed pixel at the energy-weighted mean range, pulled off the stem (and dropped as a
non-inlier) the more the smaller the clipped fraction; with no such background it is a clean stem
range out to the full w. So the widening of an edge lies in [0, w / rho]: it is corrected by
``widening`` (MeasureConfig.footprint_widening) x w / rho, by default the midpoint, the least
worst case while the background is unknown (this project's forest simulator realises about
three quarters of w, the tests' synthetic stems less: a sensor and stand calibration), and
booked with the largest variance any distribution on that interval can have,
(w / rho)^2 / 4 (common to all rings: the same physics at the same range). The quantisation phase
differs between sweeps, so its variance averages over the sweeps of the window.
Frame: horizontal site EN metres; angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.measure.arrays import group_medians, median
from edge.measure.errors import MeasureError
from edge.measure.occlusion import beam_elevation

__all__ = [
    "ExtremeEstimate",
    "edge_geometry",
    "edge_offset_moments",
    "extreme_points_diameter",
    "footprint_half_width_m",
    "ring_labels",
]


def ring_labels(
    xyz: np.ndarray, sensor_xyz: np.ndarray, gap_rad: float = 0.0044,
    sweep: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) int ring index per point, one per (sweep, laser): within each sweep (sweep (N,) int;
    None: all one sweep) the beam elevations seen from each point's sensor position, sorted,
    split where consecutive ones differ by more than gap_rad. A window of merged sweeps sees the
    stem from several sensor positions; a ring across sweeps would mix their silhouettes."""
    elev = beam_elevation(xyz, sensor_xyz)
    sw = np.zeros(len(xyz), dtype=np.int64) if sweep is None else np.asarray(sweep, np.int64)
    order = np.lexsort((elev, sw))
    new_sweep = np.diff(sw[order]) != 0
    breaks = np.concatenate([[0], ((np.diff(elev[order]) > gap_rad) | new_sweep).astype(int)])
    labels = np.empty(len(xyz), dtype=int)
    labels[order] = np.cumsum(breaks)
    return labels


def footprint_half_width_m(range_m, exit_width_m: float, divergence_rad: float):
    """Half-width (m) of the beam footprint at range_m: (exit width + divergence x range) / 2."""
    return 0.5 * (exit_width_m + divergence_rad * np.asarray(range_m, dtype=np.float64))


def edge_geometry(
    xy: np.ndarray, sensor_xy: np.ndarray, rings: np.ndarray, *, exit_width_m: float,
    divergence_rad: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per point (N,): its lateral distance (m, at its range) from its ring's outermost sample on
    the nearer side, the footprint half-width w (m) at its range and the ring's azimuth step
    as a lateral distance at its range (m; the mean spacing of the ring's samples), and the side
    of the silhouette it is nearer to (0: the lower azimuth, 1: the upper).

    The outermost sample of a ring fired while its footprint still clipped the stem, so it lies
    up to w outside the true silhouette; a sample whose beam centre passes outside the silhouette
    (lateral distance < w from the outermost one) reports the stem range at a point radially up
    to w off the surface, outward (at the silhouette the ray is tangent, so a lateral offset is a
    radial one)."""
    xy = np.asarray(xy, np.float64)
    sxy = np.asarray(sensor_xy, np.float64)
    lat_out = np.full(len(xy), np.inf)
    w_out = np.zeros(len(xy))
    step_out = np.zeros(len(xy))
    side_out = np.zeros(len(xy), dtype=np.int64)
    if len(xy) == 0:
        return lat_out, w_out, step_out, side_out
    v = xy - sxy
    rng = np.hypot(v[:, 0], v[:, 1])
    order, starts, counts = _ring_runs(rings)
    # each ring's mean direction as the reference azimuth (a ring covers well under 180 deg)
    ref = np.add.reduceat(v[order] / np.maximum(rng[order], 1e-9)[:, None], starts, axis=0)
    ref = np.repeat(ref / np.maximum(np.linalg.norm(ref, axis=1), 1e-12)[:, None], counts,
                    axis=0)
    vo = v[order]
    az = np.arctan2(ref[:, 0] * vo[:, 1] - ref[:, 1] * vo[:, 0], (vo * ref).sum(axis=1))
    lo = np.repeat(np.minimum.reduceat(az, starts), counts)
    hi = np.repeat(np.maximum.reduceat(az, starts), counts)
    lat_out[order] = rng[order] * np.minimum(az - lo, hi - az)
    w_out[order] = footprint_half_width_m(rng[order], exit_width_m, divergence_rad)
    step_out[order] = rng[order] * (hi - lo) / np.maximum(np.repeat(counts, counts) - 1, 1)
    side_out[order] = (hi - az < az - lo).astype(np.int64)
    return lat_out, w_out, step_out, side_out


def edge_offset_moments(
    lat_m: np.ndarray, w_m: np.ndarray, step_m: np.ndarray, k: int = 8, widening: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """(mean, 1-sigma) of the outward radial offset (m) of a sample lat_m from its ring's
    outermost sample: the outermost one lies eps - u outside the true silhouette, with the
    footprint widening eps in [0, w] and the azimuth quantisation u ~ U(0, step); a sample lat
    further in lies x = eps - u - lat outside, and off the surface by max(x, 0) (outside the
    silhouette the ray is tangent: a lateral offset is radial; inside it is a surface sample).

    The mean takes eps uniform on [0, w]; the spread takes the distribution of eps on [0, w] with
    the largest variance (half at 0, half at w; how far the clipped returns still give a stem
    range depends on the unknown background, see edge.measure.extreme), as the extreme-points
    candidate does. Midpoint quadrature over u (and eps), k nodes each. ``widening``: the mean
    of eps as a share of w (MeasureConfig.footprint_widening; 0.5: eps uniform on [0, w], else
    uniform on the widest interval within [0, w] with that mean)."""
    q = (np.arange(k) + 0.5) / k
    lo, hi = max(0.0, 2 * widening - 1), min(1.0, 2 * widening)
    w = np.asarray(w_m, float)[:, None, None]
    u = np.asarray(step_m, float)[:, None, None] * q[None, None, :]
    lat = np.asarray(lat_m, float)[:, None, None]
    mean = np.maximum(w * (lo + (hi - lo) * q[None, :, None]) - u - lat, 0.0).mean(axis=(1, 2))
    x_w = np.maximum(w - u - lat, 0.0)[:, 0, :]  # eps = w (eps = 0 gives x = 0)
    m2 = 0.5 * x_w.mean(axis=1)
    var = 0.5 * (x_w**2).mean(axis=1) - m2**2 + (m2 - mean) ** 2
    return mean, np.sqrt(np.maximum(var, 0.0))


def edge_samples(
    xy: np.ndarray, sensor_xy: np.ndarray, rings: np.ndarray, mask: np.ndarray, *,
    exit_width_m: float, divergence_rad: float, widening: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The circle fits' view of the edge samples of the points ``mask`` (N,) selects (EN m, their
    sensors' EN m, ring labels): per point (N,), the expected outward radial offset (m) and its
    1-sigma (m) of a sample within w of its ring's outermost one (edge_geometry,
    edge_offset_moments; 0 elsewhere), and its silhouette side as a group of errors common to
    its points (the widening of one side is one physical error for all its rings: the same
    background behind it; -1 for points off the edges)."""
    n = len(xy)
    lat, w_fp, st_fp = np.full(n, np.inf), np.zeros(n), np.zeros(n)
    side = np.zeros(n, dtype=np.int64)
    lat[mask], w_fp[mask], st_fp[mask], side[mask] = edge_geometry(
        xy[mask], sensor_xy[mask], rings[mask], exit_width_m=exit_width_m,
        divergence_rad=divergence_rad)
    offsets, sigmas = np.zeros(n), np.zeros(n)
    clip = lat < w_fp
    offsets[clip], sigmas[clip] = edge_offset_moments(lat[clip], w_fp[clip], st_fp[clip],
                                                      widening=widening)
    return offsets, sigmas, np.where(clip, side, -1)


@dataclass(frozen=True)
class ExtremeEstimate:
    """Extreme-points (silhouette) estimate of one stem section.

    radius_m and centre_en (site EN m) with their LiDAR-noise variances (m^2): var_radius and
    cov_centre (2x2), which include azimuth quantisation, beam divergence, angle and range noise;
    var_radius_footprint: the beam footprint's share of var_radius (the widening of the
    silhouette, the same physics in every sweep that sees the stem from that range).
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
    var_radius_footprint: float = 0.0


def extreme_points_diameter(
    xy: np.ndarray,
    sensor_xy: np.ndarray,
    rings: np.ndarray,
    centre_guess: np.ndarray,
    *,
    range_sigma_m: float,
    angle_sigma_rad: float,
    beam_divergence_rad: float = 0.003,
    beam_exit_width_m: float = 0.0127,
    min_ring_points: int = 2,
    occluder_xy: np.ndarray | None = None,
    n_sweeps: int = 1,
    widening: float = 0.5,
    occluder_ring: np.ndarray | None = None,
) -> ExtremeEstimate:
    """Silhouette-based radius and centre from the stem's inlier points, ring by ring.

    xy, sensor_xy: (N, 2) site EN m; rings: (N,) ring labels; centre_guess: (2,) EN m (e.g. the
    circle fit's centre, only used to orient angles); occluder_xy: (M, 2) other points of the
    candidate (not the stem's): a ring whose silhouette edge has one of them in front of the stem
    within three azimuth steps is occluded there and left out (occluder_ring (M,): the ring label
    each one hides, -1 for any ring; None: all -1); n_sweeps: how many sweeps the
    rings come from (their azimuth quantisation phases are independent). Raises MeasureError
    without a usable ring.
    """
    radii, centres, steps, halves, fronts, dists, n_central, widen = _ring_silhouettes(
        np.asarray(xy, float), np.asarray(sensor_xy, float), np.asarray(rings),
        np.asarray(centre_guess, float), range_sigma_m, beam_divergence_rad, beam_exit_width_m,
        min_ring_points,
        np.zeros((0, 2)) if occluder_xy is None else np.asarray(occluder_xy, float), widening,
        occluder_ring)
    if not len(radii):
        raise MeasureError("no ring with enough points for the extreme-points diameter")
    # a ring cut by an occluder or by the end of the stem sees a narrower silhouette, never a
    # wider one: drop rings narrower than the median by more than two azimuth steps
    full = halves >= median(halves) - 2 * median(steps) / 2
    radii, centres, steps, halves, fronts, dists, n_central, widen = (
        v[full] for v in (radii, centres, steps, halves, fronts, dists, n_central, widen))
    n = len(radii)
    r = float(radii.mean())
    centre = np.mean(centres, axis=0)
    step = median(steps)
    half = float(np.mean(halves))
    rho_f = float(np.mean(fronts))
    d = float(np.mean(dists))
    s = np.sin(half)
    # per-edge azimuth variance: quantisation common to the rings of one sweep (independent
    # between sweeps), angle noise averages over the rings; the footprint widening's distribution
    # within [0, w_ang] is not known: the largest variance any distribution on that interval can
    # have, w_ang^2 / 4, the same at both edges (the same physics), so not halved for the width
    w_ang = float(np.mean(widen))
    var_edge = step**2 / 12 / max(1, n_sweeps) + angle_sigma_rad**2 / n
    var_half = var_edge / 2 + w_ang**2 / 4
    var_bis = var_edge / 2 + w_ang**2 / 8
    dr_dhalf = rho_f * np.cos(half) / (1 - s) ** 2
    dr_drho = s / (1 - s)
    var_rho = (np.pi / 2) * range_sigma_m**2 / int(n_central.sum())  # variance of a median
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
        ring_radii_m=radii,
        view_dir=u,
        var_radius_footprint=float(dr_dhalf**2 * w_ang**2 / 4),
    )


def _ring_runs(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points in ring order (stable: point order within a ring), and each ring's first
    position in that order and point count."""
    order = np.argsort(rings, kind="stable")
    r_sorted = rings[order]
    starts = np.flatnonzero(np.concatenate([[True], r_sorted[1:] != r_sorted[:-1]]))
    return order, starts, np.diff(np.concatenate([starts, [len(order)]]))


def _ring_silhouettes(xy, sensor_xy, rings, centre_guess, range_sigma_m, beam_divergence_rad,
                      beam_exit_width_m, min_ring_points, occ, widening=0.5, occ_ring=None):
    """Each usable ring's silhouette estimate (see extreme_points_diameter), all rings at once:
    (radius, centre (2,), azimuth step, half-width, front range, centre distance, central
    points, footprint half-angle) per ring, in ring order. A ring is left out with fewer than
    min_ring_points points, a half-width outside (0, 1.2) rad, or an occluder in front of its
    silhouette edge (within three azimuth steps; occ_ring: the ring each occluder hides, -1
    any)."""
    order, starts, counts = _ring_runs(rings)
    big = counts >= min_ring_points
    if not big.any():
        return tuple(np.zeros((0, 2)) if k == 1 else np.zeros(0) for k in range(8))
    # the points of the rings with enough of them, ring by ring (ring order, then point order)
    take = np.repeat(big, counts)
    sel = order[take]
    counts = counts[big]
    n_ring = len(counts)
    seg = np.repeat(np.arange(n_ring), counts)
    first = np.cumsum(counts) - counts
    # each ring's mean sensor position, and its direction to the centre guess
    s_k = np.add.reduceat(sensor_xy[sel], first, axis=0) / counts[:, None]
    v = xy[sel] - s_k[seg]
    c_dir = centre_guess - s_k
    c_dir = c_dir / np.maximum(np.sqrt(c_dir[:, 0] ** 2 + c_dir[:, 1] ** 2), 1e-9)[:, None]
    c0, c1 = c_dir[seg, 0], c_dir[seg, 1]
    az = np.arctan2(c0 * v[:, 1] - c1 * v[:, 0], v[:, 0] * c0 + v[:, 1] * c1)
    # azimuths sorted within each ring: edges, and the step (median spacing)
    by_az = np.lexsort((az, seg))
    az_sorted = az[by_az]
    last = first + counts - 1
    az_lo, az_hi = az_sorted[first], az_sorted[last]
    gaps = np.diff(az_sorted)
    inner = np.ones(len(gaps), bool)
    inner[last[:-1]] = False  # a difference across two rings
    step = group_medians(seg[1:][inner], gaps[inner])[1]  # every ring has gaps
    # the footprint's half-angle at the edges: each edge is widened by U-like [0, w_ang]
    rng_all = np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2)
    position = np.arange(len(az))
    lo_at = np.minimum.reduceat(np.where(az == az_lo[seg], position, len(az)), first)
    hi_at = np.minimum.reduceat(np.where(az == az_hi[seg], position, len(az)), first)
    rng_edge = 0.5 * (rng_all[lo_at] + rng_all[hi_at])
    w_ang = footprint_half_width_m(rng_edge, beam_exit_width_m, beam_divergence_rad) / np.maximum(
        rng_edge, 1e-3)
    half = 0.5 * (az_hi - az_lo + step) - widening * w_ang
    bis = 0.5 * (az_hi + az_lo)
    s = np.sin(half)
    # each point's range at angle a from the bisector gives the centre distance d:
    # rho = d (cos a - sqrt(sin^2 theta - sin^2 a)); the median over the central 70 % of the
    # silhouette is unbiased by range noise (a minimum range is not)
    a = az - bis[seg]
    central = np.abs(a) < 0.7 * half[seg]
    # a small or far stem's ring holds two or three samples, widened outward by the footprint, so
    # its central 70 % may hold none or one: such a ring takes d from all its samples (an error
    # delta in d moves r by delta sin(theta) only). Dropping it instead keeps only the rings whose
    # quantisation phase gave an extra sample, the wider ones (a +2 to +3 cm DBH bias on stems
    # under 15 cm at 10-20 m)
    n_c = np.bincount(seg[central], minlength=n_ring)
    few = n_c < 2
    central |= few[seg]
    n_c = np.where(few, counts, n_c)
    ok = (half > 0) & (half < 1.2)
    central &= ok[seg]
    ac = a[central]
    d_i = rng_all[central] / (np.cos(ac) - np.sqrt(np.maximum(s[seg[central]] ** 2
                                                           - np.sin(ac) ** 2, 0.0)))
    ring_c = seg[central]
    d_k = np.full(n_ring, np.nan)
    used = np.flatnonzero(ok)
    if len(used):
        compact = np.cumsum(ok) - 1  # ring -> index among the used rings
        d_k[used] = group_medians(compact[ring_c], d_i)[1]  # every used ring has points
    rho_f = d_k * (1 - s)
    r = rho_f * s / (1 - s)
    if len(occ) and len(used):
        vo = occ[None, :, :] - s_k[used, None, :]  # (rings, M, 2)
        cu0, cu1 = c_dir[used, 0, None], c_dir[used, 1, None]
        az_o = np.arctan2(cu0 * vo[..., 1] - cu1 * vo[..., 0],
                          vo[..., 0] * cu0 + vo[..., 1] * cu1)
        reach = (rho_f[used] - 3 * range_sigma_m)[:, None]
        front = np.sqrt(vo[..., 0] ** 2 + vo[..., 1] ** 2) < reach
        lo, hi, st = az_lo[used, None], az_hi[used, None], step[used, None]
        near_edge = ((az_o > lo - 3 * st) & (az_o < lo + st)) | ((az_o > hi - st)
                                                                  & (az_o < hi + 3 * st))
        if occ_ring is not None:  # an occluder hides its own ring (or, at -1, any)
            label = rings[order[starts[big]]][used, None]
            near_edge &= (occ_ring[None, :] < 0) | (occ_ring[None, :] == label)
        ok[used[(front & near_edge).any(axis=1)]] = False
    ca, sa = np.cos(bis), np.sin(bis)
    u = np.stack([c_dir[:, 0] * ca - c_dir[:, 1] * sa, c_dir[:, 0] * sa + c_dir[:, 1] * ca],
                 axis=1)
    centres = s_k + (rho_f + r)[:, None] * u
    return (r[ok], centres[ok], step[ok], half[ok], rho_f[ok], (rho_f + r)[ok], n_c[ok],
            w_ang[ok])
