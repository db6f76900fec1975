"""Algebraic circle fits of a stem cross-section in the horizontal plane (site ENU metres).

Kasa, Pratt and Taubin fits (Chernov, "Circular and linear regression", 2010), a name dispatch with
MAD trimming, and a vectorised MSAC three-point circle: the initial values of the geometric fit in
edge.measure.circle. Inputs are (N, 2) arrays of EN coordinates (m); results are (cx, cy, r) m.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from edge.kasa import kasa_circle
from edge.measure.errors import MeasureError

__all__ = [
    "algebraic_fit",
    "fit_kasa",
    "fit_pratt",
    "fit_taubin",
    "ransac_circle",
]


def _check_xy(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
        raise MeasureError(f"a circle needs an (N>=3, 2) array of points, got shape {xy.shape}")
    if not np.isfinite(xy).all():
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
    """Kasa fit: linear least squares of x^2 + y^2 + D x + E y + F = 0 (edge.kasa). Returns
    (cx, cy, r) m.

    Biased towards small radii on short arcs; fast and fine as an initial value.
    """
    xy = _check_xy(xy)
    cx, cy, r, _ = kasa_circle(xy)
    if not r < 1e4 * _spread(xy - xy.mean(axis=0)):
        raise MeasureError("algebraic circle fit degenerated to a line (points are collinear)")
    return cx, cy, r


def fit_pratt(xy: np.ndarray) -> tuple[float, float, float]:
    """Pratt fit (constraint B^2 + C^2 - 4AD = 1). Returns (cx, cy, r) m."""
    xy = _check_xy(xy)
    mean = xy.mean(axis=0)
    p = xy - mean
    design = np.column_stack([(p**2).sum(axis=1), p, np.ones(len(p))])
    moments = design.T @ design / len(p)
    cmat = np.array([[0, 0, 0, -2], [0, 1, 0, 0], [0, 0, 1, 0], [-2, 0, 0, 0]], float)
    vals, vecs = scipy.linalg.eig(moments, cmat)
    vals = np.real(vals)
    ok = np.isfinite(vals) & (vals > -1e-12 * max(1.0, np.abs(moments).max()))
    if not np.any(ok):
        raise MeasureError("pratt circle fit found no admissible eigenvalue")
    k = np.flatnonzero(ok)[np.argmin(vals[ok])]
    return _from_algebraic(np.real(vecs[:, k]), mean, _spread(p))


def fit_taubin(xy: np.ndarray) -> tuple[float, float, float]:
    """Taubin fit (gradient-weighted algebraic). Returns (cx, cy, r) m; the best initialiser.

    Chernov's SVD form: on centred data with z = x^2 + y^2, the right singular vector of
    [(z - mean z) / (2 sqrt(mean z)), x, y] of the smallest singular value is the solution of
    the Taubin eigenproblem (A scaled by 2 sqrt(mean z), D = -A mean z), without a generalised
    eigensolver."""
    xy = _check_xy(xy)
    mean = xy.mean(axis=0)
    p = xy - mean
    z = (p**2).sum(axis=1)
    z_mean = float(z.mean())
    if z_mean <= 0:
        raise MeasureError("algebraic circle fit degenerated to a point (coincident points)")
    root = 2 * np.sqrt(z_mean)
    design = np.column_stack([(z - z_mean) / root, p])
    a0, b, c = np.linalg.svd(design, full_matrices=False)[2][-1]
    big_a = a0 / root
    return _from_algebraic(np.array([big_a, b, c, -z_mean * big_a]), mean, _spread(p))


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
