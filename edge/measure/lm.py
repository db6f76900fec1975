"""Levenberg-Marquardt solver of the leaning-circle fit with scipy's robust losses.

Parameters p = [cx, cy, r, lean_x, lean_y]: centre (site EN m) at the reference height, radius (m)
and the axis lean (dx/dz, dy/dz). Residuals are radial distances (m) divided by the per-point
1-sigma (m), plus the two lean-prior terms; the losses rho(q) and IRLS weights rho'(q) are
scipy.optimize.least_squares' at q = (residual / f_scale)^2. Used by edge.measure.circle.
"""

from __future__ import annotations

import numpy as np

from edge.measure.errors import MeasureError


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
