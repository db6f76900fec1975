"""The DBH candidates that measure_stem reconciles (circle fit, slices, extreme points), each
with its per-stage variance parts, and a small vectorised helper.

Units: DBH in cm (variances cm^2), centres in site EN metres (covariances m^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.measure import uncertainty as unc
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
