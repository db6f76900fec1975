"""Circle fits of a stem cross-section in the horizontal plane (site ENU metres).

The public fit entry points: the geometric fit by Levenberg-Marquardt (edge.measure.lm) with a
robust loss, a stem-lean term and its parameter covariance from the Jacobian; the stem-section fit
fit_robust; per-point LiDAR noise sigmas. The algebraic initialisations (Kasa, Pratt, Taubin;
Chernov, "Circular and linear regression", 2010) and MSAC live in edge.measure.algebraic and are
re-exported here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from edge.measure.algebraic import _check_on_circle as _check_on_circle  # re-exported
from edge.measure.algebraic import (
    _check_xy,
    algebraic_fit,
    fit_kasa,
    fit_pratt,
    fit_taubin,
    ransac_circle,
)
from edge.measure.algebraic import _from_algebraic as _from_algebraic  # re-exported
from edge.measure.algebraic import _spread as _spread  # re-exported
from edge.measure.arrays import median
from edge.measure.errors import MeasureError
from edge.measure.lm import _loss_rho as _loss_rho  # re-exported
from edge.measure.lm import _loss_weights, _point_residuals_jacobian, _robust_lm

__all__ = [
    "CircleFit",
    "algebraic_fit",
    "circle_residuals",
    "fit_geometric",
    "fit_kasa",
    "fit_pratt",
    "fit_robust",
    "fit_taubin",
    "plain_circle_fit",
    "radial_point_sigmas",
    "ransac_circle",
]


def radial_point_sigmas(
    xy: np.ndarray,
    sensor_xy: np.ndarray,
    centre: np.ndarray,
    range_sigma_m: float,
    angle_sigma_rad: float,
    beam_divergence_rad: float = 0.0,
    radius_m: float | None = None,
) -> np.ndarray:
    """Per-point 1-sigma (m) of the radial residual from LiDAR range and beam-angle noise.

    Range noise acts along the ray, angle noise across it (sigma_angle x range); only their
    component along the circle's normal at the point moves the residual. The beam divergence
    widens a silhouette by U(0, div/2) x range, counted as its rms in the across-ray term.
    """
    ray = xy - sensor_xy
    return _radial_sigmas(xy, ray, _row_norms(ray), centre, range_sigma_m, angle_sigma_rad,
                          beam_divergence_rad, radius_m)


def _row_norms(v: np.ndarray) -> np.ndarray:
    """np.linalg.norm(v, axis=1) of an (N, 2) array (the same sums of squares)."""
    vv = v * v
    return np.sqrt(vv[:, 0] + vv[:, 1])


def _radial_sigmas(xy, ray, rng, centre, range_sigma_m, angle_sigma_rad, beam_divergence_rad,
                   radius_m):
    """radial_point_sigmas with the rays (sensor -> point, (N, 2) m) and their lengths given."""
    normal = xy - centre
    cosphi = np.abs(np.add.reduce(ray * normal, axis=1)) / np.maximum(rng * _row_norms(normal),
                                                                    1e-12)
    cosphi = np.minimum(cosphi, 1.0)  # >= 0 already
    ang2 = angle_sigma_rad**2 + (0.5 * beam_divergence_rad) ** 2 / 3
    sin2 = 1 - cosphi**2
    var = (range_sigma_m * cosphi) ** 2 + ang2 * rng**2 * sin2
    if radius_m is not None:  # second order: range noise across the normal, (s^2 sin^2)^2/(2R^2)
        var = var + (range_sigma_m**2 * sin2) ** 2 / (2 * radius_m**2)
    return np.sqrt(np.maximum(var, 1e-6))  # floor 1 mm: no point is exact


@dataclass(frozen=True)
class CircleFit:
    """A geometric circle fit with lean. Parameters p = [cx, cy, r, lean_x, lean_y].

    Centre at height z_ref is (cx, cy) site ENU m; the axis moves by lean (dx/dz, dy/dz) per metre
    of height. cov is s^2 (J^T J)^-1 with s^2 the robust residual variance; cov_nominal is the
    sandwich propagation of the per-point LiDAR noise sigmas alone (points taken independent);
    cov_common adds what errors common to a group of points (one silhouette side's footprint
    widening, see fit_geometric) contribute beyond that.
    """

    params: np.ndarray
    cov: np.ndarray
    cov_nominal: np.ndarray
    residuals: np.ndarray  # (N,) m, signed (outside positive)
    weights: np.ndarray  # (N,) robust-loss weights in [0, 1]
    residual_rms_m: float  # robust residual rms s
    nominal_rms_m: float  # rms of the per-point noise sigmas
    z_ref: float
    n_points: int
    cov_common: np.ndarray = field(default_factory=lambda: np.zeros((5, 5)))

    @property
    def centre(self) -> np.ndarray:
        return self.params[:2]

    @property
    def radius(self) -> float:
        return float(self.params[2])




def fit_geometric(
    xy: np.ndarray,
    z: np.ndarray,
    z_ref: float,
    init: tuple[float, float, float],
    sigma_points: np.ndarray,
    *,
    loss: str = "soft_l1",
    f_scale_sigmas: float = 2.0,
    lean_prior_sigma: float = 0.1,
    offsets: np.ndarray | None = None,
    common_sigma: np.ndarray | None = None,
    groups: np.ndarray | None = None,
) -> CircleFit:
    """Geometric (orthogonal distance) circle fit with a leaning axis and a robust loss
    (Levenberg-Marquardt, the same minimiser as scipy.optimize.least_squares with that loss).

    Residuals are the radial distances divided by the per-point noise sigmas (the maximum-
    likelihood weighting for noise along the rays). xy: (N, 2) site EN m; z: (N,) heights m;
    z_ref: height the centre refers to (m); sigma_points: (N,) per-point radial 1-sigma (m);
    f_scale_sigmas: the robust loss scale in sigmas; lean_prior_sigma: zero-mean prior on dx/dz
    and dy/dz; offsets: (N,) expected outward radial offsets of the points (m), 0 by default.
    cov_nominal = (J^T W J)^-1; cov scales it by the normalised residual variance when that
    exceeds 1. common_sigma (N,) m and groups (N,) int (-1: none): a part of the points' sigma
    that is one error common to all points of a group; cov_common is its propagation beyond the
    independent share already in cov_nominal (influence vectors summed per group).
    """
    xy = _check_xy(xy)
    z = np.asarray(z, dtype=np.float64)
    sig = np.asarray(sigma_points, dtype=np.float64)
    dz = z - z_ref
    x0 = np.array([init[0], init[1], init[2], 0.0, 0.0])
    off = np.zeros(len(xy)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    args = (xy, dz, sig, lean_prior_sigma, off)
    p, ok = _robust_lm(x0, args, loss, f_scale_sigmas, np.array([0.05, 0.05, 0.05, 0.1, 0.1]))
    if not ok or not all(map(math.isfinite, p.tolist())) or p[2] <= 0:
        raise MeasureError("geometric circle fit did not converge")
    n = len(xy)
    rn, jw = _point_residuals_jacobian(p, *args)  # normalised residuals, Jacobian
    w = _loss_weights(loss, (rn / f_scale_sigmas) ** 2)
    sqrt_w = np.sqrt(w)
    jw[:n] *= sqrt_w[:, None]
    try:
        cov_nominal = np.linalg.inv(jw.T @ jw)
    except np.linalg.LinAlgError as exc:
        raise MeasureError("circle fit Jacobian is singular (degenerate point layout)") from exc
    if not np.isfinite(cov_nominal).all() or (cov_nominal.diagonal() <= 0).any():
        raise MeasureError("circle fit covariance is not positive (ill-conditioned point layout)")
    # np.add.reduce: what .sum() calls, without its Python wrapper
    w_sum = np.add.reduce(w)
    dof = max(1.0, float(w_sum) - 3.0)
    s2 = float(np.add.reduce(w * rn**2) / dof)
    r_m = rn * sig
    cov_common = np.zeros((5, 5))
    if common_sigma is not None and groups is not None:
        grp = np.asarray(groups)
        e = sqrt_w * np.asarray(common_sigma, float) / sig
        infl = (cov_nominal @ jw[:n].T) * (sqrt_w * e)[None, :]  # (5, N) per-point influence
        for g in sorted(set(grp[grp >= 0].tolist())):  # np.unique's order
            hg = infl[:, grp == g]
            tot = np.add.reduce(hg, axis=1)
            cov_common += tot[:, None] * tot[None, :] - hg @ hg.T  # np.outer(tot, tot) - ...
        vals, vecs = np.linalg.eigh(0.5 * (cov_common + cov_common.T))
        cov_common = (vecs * np.clip(vals, 0, None)) @ vecs.T
    return CircleFit(
        params=p,
        cov=cov_nominal * max(s2, 1.0),
        cov_nominal=cov_nominal,
        residuals=r_m,
        weights=w,
        residual_rms_m=float(np.sqrt(np.add.reduce(w * r_m**2) / dof)),
        nominal_rms_m=float(np.sqrt(np.add.reduce(w * sig**2) / w_sum)),
        z_ref=float(z_ref),
        n_points=n,
        cov_common=cov_common,
    )


def plain_circle_fit(xy: np.ndarray) -> tuple[float, float, float]:
    """The residual-learning paper's uncorrected circle fit (seeds/001): a Kasa fit, then the
    geometric least-squares fit from it by Levenberg-Marquardt, every point weighted the same,
    no robust loss, no lean and no edge offsets. xy: (N, 2) EN m; returns (cx, cy, r) m."""
    xy = _check_xy(xy)
    n = len(xy)
    # all points at the reference height: the lean moves no residual and its prior holds it at 0
    fit = fit_geometric(xy, np.zeros(n), 0.0, fit_kasa(xy), np.full(n, 0.01), loss="linear")
    return float(fit.params[0]), float(fit.params[1]), fit.radius


def circle_residuals(fit: CircleFit, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N,) signed radial distances (m) of points (EN m, heights m) from a fitted leaning circle."""
    lean = fit.params[3:5]
    d = xy - fit.params[:2] - (np.asarray(z) - fit.z_ref)[:, None] * lean  # np.outer(dz, lean)
    return np.hypot(d[:, 0], d[:, 1]) - fit.radius


def behind_circle(fit: CircleFit, xy: np.ndarray, z: np.ndarray, sensor_xy: np.ndarray,
                  tol_m: float) -> np.ndarray:
    """(N,) True for the points (EN m, heights m) that lie on the far side of a fitted leaning
    circle as seen from their own sensor positions (EN m), beyond the tangent points by more
    than tol_m: an opaque stem gives no echo from there, so they are clutter (foliage wrapping
    the stem, a neighbour behind it)."""
    c = fit.params[:2] + (np.asarray(z) - fit.z_ref)[:, None] * fit.params[3:5]
    to_sensor = sensor_xy - c
    d = np.maximum(np.hypot(to_sensor[:, 0], to_sensor[:, 1]), fit.radius)
    along = np.add.reduce((xy - c) * to_sensor, axis=1) / d
    return along < fit.radius**2 / d - tol_m


def fit_robust(
    xy: np.ndarray,
    z: np.ndarray,
    z_ref: float,
    sensor_xy: np.ndarray,
    *,
    range_sigma_m: float,
    angle_sigma_rad: float,
    beam_divergence_rad: float = 0.0,
    loss: str = "soft_l1",
    f_scale_sigmas: float = 2.0,
    lean_prior_sigma: float = 0.1,
    inlier_sigmas: float = 3.0,
    algebraic: str = "taubin",
    init: tuple[float, float, float] | None = None,
    offsets: np.ndarray | None = None,
    extra_sigma: np.ndarray | None = None,
    groups: np.ndarray | None = None,
    max_fits: int = 3,
    inliers: bool = True,
) -> tuple[CircleFit, np.ndarray | None]:
    """The stem-section fit: MSAC initialisation (algebraic where that fails), geometric fit
    with the robust loss on the points near it, then refits on the points within inlier_sigmas
    of the fit (a robust loss alone still leans towards many one-sided mixed pixels). Returns
    the fit and the (N,) inlier mask.

    init (cx, cy, r): a known start (e.g. the breast-height fit for points already selected as
    its inliers); without it, an algebraic (Taubin) fit that has every point within the inlier
    tolerance is the start (MSAC would find the same consensus set), else MSAC. offsets (N,):
    expected outward radial offsets of the points (m); extra_sigma (N,): radial 1-sigma (m)
    added in quadrature to the LiDAR noise (e.g. beam-footprint edge samples); groups (N,) int
    (-1: none): extra_sigma is one error common to the points of a group (see fit_geometric);
    max_fits: geometric fits at most (refits while the inlier set changes); inliers False: the
    caller takes no mask (None is returned for it), so none is computed after the last allowed
    fit."""
    xy = _check_xy(xy)
    sensor_xy = np.asarray(sensor_xy, dtype=np.float64)
    ray = xy - sensor_xy
    rng = _row_norms(ray)
    tol = inlier_sigmas * max(1e-3, median(np.hypot(range_sigma_m, angle_sigma_rad * rng)))
    if init is None:
        try:
            alg = fit_taubin(xy)
            d_alg = np.abs(np.hypot(xy[:, 0] - alg[0], xy[:, 1] - alg[1]) - alg[2])
            if np.all(d_alg < tol):
                init = alg
        except MeasureError:
            pass
    if init is None:
        try:
            init = ransac_circle(xy, tol)
        except MeasureError:
            init = algebraic_fit(xy, algebraic, trim_iterations=2)
    off = np.zeros(len(xy)) if offsets is None else np.asarray(offsets, np.float64)
    extra2 = 0.0 if extra_sigma is None else np.asarray(extra_sigma, np.float64) ** 2
    keep = np.abs(np.hypot(xy[:, 0] - init[0], xy[:, 1] - init[1]) - init[2] - off) < tol
    common = None if extra_sigma is None else np.asarray(extra_sigma, float)
    if common is not None and common.shape != (len(xy),):  # broadcast_to costs ~10 us a call
        common = np.broadcast_to(common, (len(xy),))
    grp = None if groups is None else np.asarray(groups)
    fit = None
    for i in range(max_fits):
        sig = _radial_sigmas(xy, ray, rng, np.array(init[:2]), range_sigma_m, angle_sigma_rad,
                             beam_divergence_rad, min(max(float(init[2]), 0.02), 1.0))
        sig = np.sqrt(sig**2 + extra2)
        n_keep = int(np.count_nonzero(keep))
        if n_keep < 5:
            raise MeasureError(f"only {n_keep} inliers left for the circle fit")
        fit = fit_geometric(xy[keep], z[keep], z_ref, init, sig[keep], loss=loss,
                            f_scale_sigmas=f_scale_sigmas, lean_prior_sigma=lean_prior_sigma,
                            offsets=off[keep],
                            common_sigma=None if common is None else common[keep],
                            groups=None if grp is None else grp[keep])
        if not inliers and i == max_fits - 1:
            return fit, None  # no refit follows: its mask is only the caller's, who takes none
        init = tuple(fit.params[:3])
        scale = max(1.0, fit.residual_rms_m / max(fit.nominal_rms_m, 1e-9))
        new_keep = np.abs(circle_residuals(fit, xy, z) - off) < inlier_sigmas * scale * sig
        if (new_keep == keep).all():  # np.array_equal of two (N,) masks
            break
        keep = new_keep
    return fit, keep if inliers else None
