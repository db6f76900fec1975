"""The DBH candidates that measure_stem reconciles (circle fit, slices, extreme points), each
with its per-stage variance parts, and their joint covariance for the reconciliation.

Units: DBH in cm (variances cm^2), centres in site EN metres (covariances m^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.measure import uncertainty as unc
from edge.measure.arrays import median
from edge.measure.circle import CircleFit
from edge.measure.extreme import ExtremeEstimate


@dataclass(frozen=True)
class Candidate:
    """One DBH candidate: value (cm), centre (EN m) and its per-stage parts."""

    name: str
    dbh_cm: float
    centre: np.ndarray
    var_lidar: float  # cm^2
    var_fit: float  # cm^2
    var_edge: float  # cm^2, the beam footprint's widening of the silhouette sides (shared by
    #   all candidates: the same physical edges; uncertainty.FOOTPRINT_COMMON of it is common
    #   to a stem's readings)
    kind: str  # "circle" | "extreme": which shape-error model applies
    excess_rel: float  # relative 1-sigma of the outline's excess residual (own, independent)
    cov_lidar: np.ndarray  # m^2 (including the common edge part)
    cov_fit: np.ndarray  # m^2
    # cm^2, the square of the fit's second-order radius bias on a short arc, cov_rr / R (the
    # delta method for R = chord^2 / (8 sagitta)). circle_candidate takes it off the value; what
    # is left of it (its coefficient is known to within about a third) every reading of the view
    # shares, so measure_stem's weights count this much of the random variance as systematic
    var_bias: float = 0.0


def circle_candidate(name: str, fit: CircleFit, range_sigma_m: float,
                     debias: float = 0.0) -> Candidate:
    """The candidate of a circle fit (the band's or the slices'). debias: the short-arc radius
    bias taken off, r / (1 + debias cov_rr / r^2) (about r - debias cov_rr / r, and never below
    zero; MeasureConfig.short_arc_debias), the centre moved with it along its regression on r
    (cov_cr / cov_rr): a short arc's fitted circle is too large and too far behind the arc."""
    r = fit.radius
    r_safe = max(r, 0.02)  # m: the second-order terms below stay finite on a tiny circle
    v = float(fit.cov[2, 2])
    dr = r - r / (1.0 + debias * v / r_safe**2)
    centre = fit.centre - fit.cov[:2, 2] / v * dr
    dbh = 200.0 * (r - dr)
    var_lidar = 4e4 * fit.cov_nominal[2, 2]
    # the errors-in-variables bias of a geometric fit with noise along the rays, of order
    # sigma^2 / R in radius (second order, not removed by the fit), counted as uncertainty
    eiv = range_sigma_m**2 / r_safe
    var_fit = max(0.0, 4e4 * v - var_lidar) + 4e4 * eiv**2
    excess = unc.excess_residual_m(fit.residual_rms_m, fit.nominal_rms_m, fit.weights.sum() - 3)
    cov_lidar = fit.cov_nominal[:2, :2]
    return Candidate(
        name,
        dbh,
        centre,
        var_lidar,
        var_fit,
        4e4 * fit.cov_common[2, 2],
        "circle",
        excess / max(fit.radius, 1e-3),
        cov_lidar + fit.cov_common[:2, :2],
        unc.psd(fit.cov[:2, :2] - cov_lidar),
        4e4 * (v / r_safe) ** 2,
    )


def extreme_candidate(ext: ExtremeEstimate) -> Candidate:
    return Candidate(
        "extreme",
        200.0 * ext.radius_m,
        ext.centre_en,
        4e4 * (ext.var_radius - ext.var_radius_footprint),
        0.0,
        4e4 * ext.var_radius_footprint,
        "extreme",
        0.0,
        ext.cov_centre,
        np.zeros((2, 2)),
    )


@dataclass(frozen=True)
class CandidateCovariance:
    """The joint errors of C candidates (cm^2): ``outline`` (K, C, C) each outline harmonic's
    covariance of their shape errors, ``shape`` (C, C) the outline's plus each one's own excess,
    ``noise`` (C, C) the LiDAR, fit and edge parts with their correlations, ``extreme`` (C,) bool
    which are extreme-points candidates, and ``weight_var`` (C,) each one's variance as the
    tree's fused DBH weighs it."""

    outline: np.ndarray
    shape: np.ndarray
    noise: np.ndarray
    extreme: np.ndarray
    weight_var: np.ndarray


def candidate_covariance(candidates: list[Candidate], arc_deg: float,
                         harmonic_rms: tuple[float, ...], reconcile_scans: float
                         ) -> CandidateCovariance:
    """The candidates' CandidateCovariance for the reconciliation, the outline's harmonics of
    rms ``harmonic_rms`` (MeasureConfig.shape_harmonic_rms) seen over an arc of ``arc_deg``."""
    ref = median(np.array([c.dbh_cm for c in candidates]))  # shape sigmas scale with the stem,
    #   not with a wild candidate
    rel: dict[tuple[str, str], np.ndarray] = {}  # (4,) per outline harmonic
    kinds = {c.kind for c in candidates}
    for ka in kinds:
        for kb in kinds:  # shape_rel_terms is symmetric in the kinds: each pair once
            if (kb, ka) not in rel:
                rel[ka, kb] = rel[kb, ka] = unc.shape_rel_terms(ka, kb, arc_deg, harmonic_rms)
    c_outline = ref**2 * np.moveaxis(
        np.array([[rel[a.kind, b.kind] for b in candidates] for a in candidates]), -1, 0)
    c_shape = c_outline.sum(axis=0) + ref**2 * np.diag([c.excess_rel**2 for c in candidates])
    # noise: circle and slices use disjoint points; the extreme points share theirs and the
    # azimuth sampling with both, counted as fully correlated (conservative)
    s_noise = np.sqrt([c.var_lidar + c.var_fit + c.var_edge for c in candidates])
    extreme = np.array([c.kind == "extreme" for c in candidates])
    c_noise = np.where(extreme[:, None] != extreme[None, :], np.outer(s_noise, s_noise), 0.0)
    c_noise += np.diag(s_noise**2)
    # the circles' common edge parts come from the same silhouette edges: fully correlated
    s_edge = np.sqrt([c.var_edge for c in candidates])
    same_circ = ~extreme[:, None] & ~extreme[None, :] & ~np.eye(len(candidates), dtype=bool)
    c_noise += np.where(same_circ, np.outer(s_edge, s_edge), 0.0)
    # weights for the tree's fused DBH: a candidate's random variance (LiDAR, fit) counts over
    # reconcile_scans, its systematic one (shape, footprint, a short arc's radius bias) whole;
    # measure_stem's sigma is this combination's, under the full covariance
    var_sys = np.diag(c_shape) + unc.FOOTPRINT_COMMON * np.array([c.var_edge for c in candidates])
    var_random = np.diag(c_noise + c_shape) - var_sys
    short_arc = np.minimum([c.var_bias for c in candidates], var_random)
    weight_var = var_sys + short_arc + (var_random - short_arc) / max(1.0, reconcile_scans)
    return CandidateCovariance(c_outline, c_shape, c_noise, extreme, weight_var)
