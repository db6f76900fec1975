"""Circle fits of a stem cross-section in the horizontal plane (site ENU metres).

Algebraic initialisations (Kasa, Pratt, Taubin; Chernov, "Circular and linear regression", 2010)
and the geometric fit by Levenberg-Marquardt-type trust region (scipy.optimize.least_squares) with a
robust loss, a stem-lean term and its parameter covariance from the Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from edge.measure.errors import MeasureError

__all__ = [
    "CircleFit",
    "algebraic_fit",
    "circle_residuals",
    "fit_geometric",
    "fit_kasa",
    "fit_pratt",
    "fit_robust",
    "fit_taubin",
    "radial_point_sigmas",
    "ransac_circle",
]


def _check_xy(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
        raise MeasureError(f"a circle needs an (N>=3, 2) array of points, got shape {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise MeasureError("circle fit input holds NaN or infinite coordinates")
    return xy


def _from_algebraic(
    a: np.ndarray, mean: np.ndarray, spread: float
) -> tuple[float, float, float]:
    """Circle (cx, cy, r) from A z + B x + C y + D = 0 on centred data of rms spread (m)."""
    big_a, b, c, d = a
    if abs(big_a) * spread < 1e-9 * np.hypot(b, c) or abs(big_a) < 1e-300:
        raise MeasureError("algebraic circle fit degenerated to a line (points are collinear)")
    cx, cy = -b / (2 * big_a), -c / (2 * big_a)
    r2 = (b * b + c * c - 4 * big_a * d) / (4 * big_a * big_a)
    if r2 <= 0:
        raise MeasureError("algebraic circle fit gave an imaginary radius")
    if np.sqrt(r2) > 1e4 * spread:
        raise MeasureError("algebraic circle fit degenerated to a line (points are collinear)")
    return float(cx + mean[0]), float(cy + mean[1]), float(np.sqrt(r2))


def _spread(p: np.ndarray) -> float:
    return float(np.sqrt((p**2).sum(axis=1).mean())) + 1e-12


def fit_kasa(xy: np.ndarray) -> tuple[float, float, float]:
    """Kasa fit: linear least squares of x^2 + y^2 + D x + E y + F = 0. Returns (cx, cy, r) m.

    Biased towards small radii on short arcs; fast and fine as an initial value.
    """
    xy = _check_xy(xy)
    mean = xy.mean(axis=0)
    p = xy - mean
    z = (p**2).sum(axis=1)
    design = np.column_stack([p, np.ones(len(p))])
    (d, e, f), *_ = np.linalg.lstsq(design, -z, rcond=None)
    return _from_algebraic(np.array([1.0, d, e, f]), mean, _spread(p))


def _generalised_fit(xy: np.ndarray, constraint: str) -> tuple[float, float, float]:
    xy = _check_xy(xy)
    mean = xy.mean(axis=0)
    p = xy - mean
    z = (p**2).sum(axis=1)
    design = np.column_stack([z, p, np.ones(len(p))])
    moments = design.T @ design / len(p)
    if constraint == "pratt":
        cmat = np.array([[0, 0, 0, -2], [0, 1, 0, 0], [0, 0, 1, 0], [-2, 0, 0, 0]], float)
    else:  # taubin, on centred data
        cmat = np.diag([4 * z.mean(), 1.0, 1.0, 0.0])
    vals, vecs = scipy.linalg.eig(moments, cmat)
    vals = np.real(vals)
    ok = np.isfinite(vals) & (vals > -1e-12 * max(1.0, np.abs(moments).max()))
    if not np.any(ok):
        raise MeasureError(f"{constraint} circle fit found no admissible eigenvalue")
    k = np.flatnonzero(ok)[np.argmin(vals[ok])]
    return _from_algebraic(np.real(vecs[:, k]), mean, _spread(p))


def fit_pratt(xy: np.ndarray) -> tuple[float, float, float]:
    """Pratt fit (constraint B^2 + C^2 - 4AD = 1). Returns (cx, cy, r) m."""
    return _generalised_fit(xy, "pratt")


def fit_taubin(xy: np.ndarray) -> tuple[float, float, float]:
    """Taubin fit (gradient-weighted algebraic). Returns (cx, cy, r) m; the best initialiser."""
    return _generalised_fit(xy, "taubin")


def _check_on_circle(xy: np.ndarray, c: tuple[float, float, float]) -> tuple[float, float, float]:
    d = np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) - c[2]
    if np.sqrt(np.mean(d**2)) > 0.5 * c[2]:
        raise MeasureError("the points do not lie near any circle (collinear or scattered)")
    return c


def algebraic_fit(
    xy: np.ndarray, method: str = "taubin", trim_iterations: int = 0
) -> tuple[float, float, float]:
    """Dispatch to fit_kasa / fit_pratt / fit_taubin by name; with trim_iterations > 0 refit
    after dropping points more than 3 robust sigmas (MAD) off the circle (an initial value that
    survives mixed pixels and clutter). Returns (cx, cy, r) m."""
    fits = {"kasa": fit_kasa, "pratt": fit_pratt, "taubin": fit_taubin}
    if method not in fits:
        raise MeasureError(f"unknown algebraic circle fit {method!r}; use one of {sorted(fits)}")
    xy = _check_xy(xy)
    c = _check_on_circle(xy, fits[method](xy))
    keep = xy
    for _ in range(trim_iterations):
        d = np.hypot(keep[:, 0] - c[0], keep[:, 1] - c[1]) - c[2]
        mad = 1.4826 * np.median(np.abs(d - np.median(d))) + 1e-6
        sel = np.abs(d - np.median(d)) < 3 * mad
        if sel.sum() < 5 or sel.all():
            break
        keep = keep[sel]
        c = fits[method](keep)
    return c


def ransac_circle(
    xy: np.ndarray, tol_m: float, n_trials: int = 128, seed: int = 0
) -> tuple[float, float, float]:
    """Circle through three points with the least truncated squared distances (MSAC, truncated
    at tol_m m) of all points to it, refined by a
    Taubin fit of those inliers: an initial value that survives mixed pixels and clutter.
    Vectorised over the trials; deterministic for a given seed. Returns (cx, cy, r) m."""
    xy = _check_xy(xy)
    rng = np.random.default_rng(seed)
    n = len(xy)
    # three distinct indices per trial, uniform without replacement, drawn for all trials at once
    i0 = rng.integers(0, n, n_trials)
    i1 = rng.integers(0, n - 1, n_trials)
    i1 += i1 >= i0
    i2 = rng.integers(0, n - 2, n_trials)
    lo_i, hi_i = np.minimum(i0, i1), np.maximum(i0, i1)
    i2 += i2 >= lo_i
    i2 += i2 >= hi_i
    a, b, c = xy[i0], xy[i1], xy[i2]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1])
             + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-12
    if not ok.any():
        raise MeasureError("no three points of the set span a circle (collinear points)")
    a2, b2, c2 = (a**2).sum(1), (b**2).sum(1), (c**2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
        uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    rr = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    ok &= np.isfinite(rr) & (rr < 1e3 * _spread(xy - xy.mean(axis=0)))
    dist = np.abs(
        np.hypot(xy[None, :, 0] - ux[:, None], xy[None, :, 1] - uy[:, None]) - rr[:, None]
    )
    cost = np.where(ok, np.minimum(dist, tol_m).__pow__(2).sum(axis=1), np.inf)  # MSAC
    best = int(np.argmin(cost))
    inliers = dist[best] < tol_m
    if inliers.sum() >= 5:
        try:
            return fit_taubin(xy[inliers])
        except MeasureError:
            pass
    return float(ux[best]), float(uy[best]), float(rr[best])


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
    rng = np.linalg.norm(ray, axis=1)
    normal = xy - centre
    cosphi = np.abs((ray * normal).sum(axis=1)) / np.maximum(
        rng * np.linalg.norm(normal, axis=1), 1e-12
    )
    cosphi = np.clip(cosphi, 0.0, 1.0)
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


def _residuals(p, xy, dz, sig, prior, offset):
    d = xy - p[:2] - np.outer(dz, p[3:5])
    return np.concatenate([(np.hypot(d[:, 0], d[:, 1]) - p[2] - offset) / sig, p[3:5] / prior])


def _jacobian(p, xy, dz, sig, prior, offset):
    d = xy - p[:2] - np.outer(dz, p[3:5])
    dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    ux, uy = d[:, 0] / dist / sig, d[:, 1] / dist / sig
    jac = np.zeros((len(xy) + 2, 5))
    jac[: len(xy)] = np.column_stack([-ux, -uy, -1 / sig, -ux * dz, -uy * dz])
    jac[len(xy), 3] = 1 / prior
    jac[len(xy) + 1, 4] = 1 / prior
    return jac


def _loss_rho(loss: str, q: np.ndarray) -> np.ndarray:
    """scipy's robust losses rho(q) at q = (residual / f_scale)^2."""
    if loss == "linear":
        return q
    if loss == "huber":
        return np.where(q <= 1, q, 2 * np.sqrt(np.maximum(q, 0.0)) - 1)
    if loss == "cauchy":
        return np.log1p(q)
    if loss == "arctan":
        return np.arctan(q)
    if loss == "soft_l1":
        return 2 * (np.sqrt(1 + q) - 1)
    raise MeasureError(f"unknown robust loss {loss!r}")


def _res_jac(p, xy, dz, sig, prior, offset):
    """Normalised residuals (N + 2,) and their Jacobian (N + 2, 5) in one pass (_residuals and
    _jacobian together)."""
    n = len(xy)
    dx = xy[:, 0] - p[0] - dz * p[3]
    dy = xy[:, 1] - p[1] - dz * p[4]
    dist = np.sqrt(dx * dx + dy * dy)
    r = np.empty(n + 2)
    r[:n] = (dist - p[2] - offset) / sig
    r[n], r[n + 1] = p[3] / prior, p[4] / prior
    inv = 1.0 / (np.maximum(dist, 1e-12) * sig)
    ux, uy = dx * inv, dy * inv
    jac = np.zeros((n + 2, 5))
    jac[:n, 0], jac[:n, 1], jac[:n, 2] = -ux, -uy, -1.0 / sig
    jac[:n, 3], jac[:n, 4] = -ux * dz, -uy * dz
    jac[n, 3] = jac[n + 1, 4] = 1.0 / prior
    return r, jac


def _robust_lm(x0, args, loss, f_scale, x_scale, max_iter=100):
    """Minimise 0.5 sum f^2 rho((r_i / f)^2) over the 5 circle parameters by Levenberg-Marquardt
    on the IRLS normal equations (J^T W J + lambda diag) dx = -J^T W r, W = rho'(q): the same
    minimiser as scipy's least_squares with that loss (its stationarity condition J^T W r = 0),
    without its per-call overhead (the fit runs several times per observation). Returns (x,
    converged)."""
    n = len(args[0])
    d2 = 1.0 / np.asarray(x_scale, float) ** 2
    f2 = f_scale**2

    def cost_of(r):
        return 0.5 * (f2 * _loss_rho(loss, r[:n] ** 2 / f2).sum() + r[n] ** 2 + r[n + 1] ** 2)

    x = np.asarray(x0, float).copy()
    r, jac = _res_jac(x, *args)
    cost = cost_of(r)
    lam = 1e-3
    eye = np.eye(5)
    w = np.ones(n + 2)
    for _ in range(max_iter):
        w[:n] = _loss_weights(loss, r[:n] ** 2 / f2)
        jw = jac * w[:, None]
        a = jw.T @ jac
        g = jw.T @ r
        diag = np.maximum(np.diag(a), 1e-12 * d2)
        while True:
            try:
                dx = -np.linalg.solve(a + lam * diag * eye, g)
            except np.linalg.LinAlgError:
                lam *= 10
                if lam > 1e12:
                    return x, False
                continue
            x_new = x + dx
            r_new, jac_new = _res_jac(x_new, *args)
            cost_new = cost_of(r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10
            if lam > 1e12:
                return x, bool(np.all(np.isfinite(x)))
        # scipy's default tolerances (xtol = ftol = 1e-8)
        small = np.all(np.abs(dx) <= 1e-8 * (np.abs(x) + np.asarray(x_scale)))
        done = small or cost - cost_new <= 1e-8 * max(cost, 1e-300)
        x, r, jac, cost = x_new, r_new, jac_new, cost_new
        lam = max(lam / 10, 1e-9)
        if done:
            return x, True
    return x, True


def _loss_weights(loss: str, q: np.ndarray) -> np.ndarray:
    """IRLS weights rho'(q) of scipy's losses at q = (residual / f_scale)^2."""
    if loss == "linear":
        return np.ones_like(q)
    if loss == "huber":
        return np.where(q <= 1, 1.0, 1 / np.sqrt(np.maximum(q, 1e-300)))
    if loss == "cauchy":
        return 1 / (1 + q)
    if loss == "arctan":
        return 1 / (1 + q**2)
    return 1 / np.sqrt(1 + q)  # soft_l1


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
    if not ok or not np.all(np.isfinite(p)) or p[2] <= 0:
        raise MeasureError("geometric circle fit did not converge")
    n = len(xy)
    rn = _residuals(p, *args)[:n]  # normalised residuals
    w = _loss_weights(loss, (rn / f_scale_sigmas) ** 2)
    jw = _jacobian(p, *args)
    jw[:n] *= np.sqrt(w)[:, None]
    try:
        cov_nominal = np.linalg.inv(jw.T @ jw)
    except np.linalg.LinAlgError as exc:
        raise MeasureError("circle fit Jacobian is singular (degenerate point layout)") from exc
    if not np.all(np.isfinite(cov_nominal)) or np.any(np.diag(cov_nominal) <= 0):
        raise MeasureError("circle fit covariance is not positive (ill-conditioned point layout)")
    dof = max(1.0, float(w.sum()) - 3.0)
    s2 = float((w * rn**2).sum() / dof)
    r_m = rn * sig
    cov_common = np.zeros((5, 5))
    if common_sigma is not None and groups is not None:
        grp = np.asarray(groups)
        e = np.sqrt(w) * np.asarray(common_sigma, float) / sig
        infl = (cov_nominal @ jw[:n].T) * (np.sqrt(w) * e)[None, :]  # (5, N) per-point influence
        for g in np.unique(grp[grp >= 0]):
            hg = infl[:, grp == g]
            tot = hg.sum(axis=1)
            cov_common += np.outer(tot, tot) - hg @ hg.T
        vals, vecs = np.linalg.eigh(0.5 * (cov_common + cov_common.T))
        cov_common = (vecs * np.clip(vals, 0, None)) @ vecs.T
    return CircleFit(
        params=p,
        cov=cov_nominal * max(s2, 1.0),
        cov_nominal=cov_nominal,
        residuals=r_m,
        weights=w,
        residual_rms_m=float(np.sqrt((w * r_m**2).sum() / dof)),
        nominal_rms_m=float(np.sqrt((w * sig**2).sum() / w.sum())),
        z_ref=float(z_ref),
        n_points=n,
        cov_common=cov_common,
    )


def circle_residuals(fit: CircleFit, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N,) signed radial distances (m) of points (EN m, heights m) from a fitted leaning circle."""
    d = xy - fit.centre - np.outer(np.asarray(z) - fit.z_ref, fit.params[3:5])
    return np.hypot(d[:, 0], d[:, 1]) - fit.radius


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
) -> tuple[CircleFit, np.ndarray]:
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
    max_fits: geometric fits at most (refits while the inlier set changes)."""
    xy = _check_xy(xy)
    sensor_xy = np.asarray(sensor_xy, dtype=np.float64)
    rng = np.linalg.norm(xy - sensor_xy, axis=1)
    tol = inlier_sigmas * max(1e-3, float(np.median(np.hypot(range_sigma_m,
                                                            angle_sigma_rad * rng))))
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
    fit = None
    for _ in range(max_fits):
        sig = radial_point_sigmas(xy, sensor_xy, np.array(init[:2]), range_sigma_m,
                                  angle_sigma_rad, beam_divergence_rad,
                                  float(np.clip(init[2], 0.02, 1.0)))
        sig = np.sqrt(sig**2 + extra2)
        if keep.sum() < 5:
            raise MeasureError(f"only {int(keep.sum())} inliers left for the circle fit")
        fit = fit_geometric(xy[keep], z[keep], z_ref, init, sig[keep], loss=loss,
                            f_scale_sigmas=f_scale_sigmas, lean_prior_sigma=lean_prior_sigma,
                            offsets=off[keep],
                            common_sigma=None if extra_sigma is None else
                            np.broadcast_to(np.asarray(extra_sigma, float), (len(xy),))[keep],
                            groups=None if groups is None else np.asarray(groups)[keep])
        init = tuple(fit.params[:3])
        scale = max(1.0, fit.residual_rms_m / max(fit.nominal_rms_m, 1e-9))
        new_keep = np.abs(circle_residuals(fit, xy, z) - off) < inlier_sigmas * scale * sig
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return fit, keep
