"""Levenberg-Marquardt solver of the leaning-circle fit with scipy's robust losses.

Parameters p = [cx, cy, r, lean_x, lean_y]: centre (site EN m) at the reference height, radius (m)
and the axis lean (dx/dz, dy/dz). Residuals are radial distances (m) divided by the per-point
1-sigma (m), plus the two lean-prior terms; the losses rho(q) and IRLS weights rho'(q) are
scipy.optimize.least_squares' at q = (residual / f_scale)^2. Used by edge.measure.circle.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dgesv

from edge.measure.errors import MeasureError


def _point_residuals_jacobian(p, xy, dz, sig, prior, offset):
    """(N,) normalised point residuals (hypot(dx, dy) - r - offset) / sigma (the prior terms are
    lean / prior) and the (N + 2, 5) Jacobian of all N + 2 residuals at p (see _Problem)."""
    n = len(xy)
    d = xy - p[:2] - dz[:, None] * p[3:5]  # np.outer(dz, lean)
    h = np.hypot(d[:, 0], d[:, 1])
    rn = (h - p[2] - offset) / sig
    dist = np.maximum(h, 1e-12)
    neg_u = -(d / dist[:, None] / sig[:, None])  # -(ux, uy)
    jac = np.zeros((n + 2, 5))
    jac[:n, :2] = neg_u
    jac[:n, 2] = -1 / sig
    jac[:n, 3:5] = neg_u * dz[:, None]
    jac[n, 3] = 1 / prior
    jac[n + 1, 4] = 1 / prior
    return rn, jac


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


class _Problem:
    """One leaning-circle fit's fixed data, laid out once for the solver's iterations.

    residuals(p): r_i = (sqrt(dx_i^2 + dy_i^2) - r - offset_i) / sigma_i with (dx, dy) = xy_i -
    (cx, cy) - dz_i (lean_x, lean_y), then the prior terms lean / prior; the coordinates are
    held as two contiguous rows so both axes go through one numpy call. jacobian(): d r_i / d p
    = -(ux, uy, 1 / sigma, ux dz, uy dz) with (ux, uy) = (dx, dy) / (dist sigma), and the prior
    rows; written into one buffer whose constant parts (the radius column, the prior rows) are
    set once. linearise(): the normal equations J^T W J and J^T W r from buffers too."""

    def __init__(self, xy, dz, sig, prior, offset) -> None:
        n = self.n = len(xy)
        self.xy_rows = np.ascontiguousarray(np.asarray(xy, float).T)  # (2, N)
        self.dz, self.sig, self.prior, self.offset = dz, sig, prior, offset
        self.jac = np.zeros((n + 2, 5))
        self.jac[:n, 2] = -1.0 / sig
        self.jac[n, 3] = self.jac[n + 1, 4] = 1.0 / prior
        self.jw = np.empty((n + 2, 5))
        # two pairs of weight buffers (N + 2,), gradient and curvature weights: the accepted
        # point's and a trial point's; the prior terms' weights stay 1
        self.w_bufs = ((np.ones(n + 2), np.ones(n + 2)), (np.ones(n + 2), np.ones(n + 2)))

    def residuals(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised residuals (N + 2,) at p (a new array), with the (2, N) offsets from the
        axis and their (N,) norms for jacobian()."""
        n = self.n
        d = self.xy_rows - p[:2, None] - p[3:5, None] * self.dz  # (2, N): dx, dy
        dd = d * d
        dist = np.sqrt(dd[0] + dd[1])
        r = np.empty(n + 2)
        np.divide(dist - p[2] - self.offset, self.sig, out=r[:n])
        r[n], r[n + 1] = p[3] / self.prior, p[4] / self.prior
        return r, d, dist

    def jacobian(self, d: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """The (N + 2, 5) Jacobian from residuals()' offsets and norms: the problem's buffer,
        overwritten by the next call."""
        n = self.n
        # d * (-1 / x) is -(d / x) bit for bit (rounding is symmetric in the sign): no negation
        neg_inv = -1.0 / (np.maximum(dist, 1e-12) * self.sig)
        cols = self.jac.T  # (5, N + 2) view: the Jacobian's columns
        np.multiply(d, neg_inv, out=cols[:2, :n])  # -ux, -uy
        np.multiply(cols[:2, :n], self.dz, out=cols[3:5, :n])  # -ux dz, -uy dz
        return self.jac

    def linearise(self, r, d, dist, w, h) -> tuple[np.ndarray, np.ndarray]:
        """(J^T H J (5, 5), J^T W r (5,)) at residuals r (with residuals()' d, dist): the
        Gauss-Newton Hessian and the gradient of the robust cost, from the gradient weights w =
        rho'(q) and the curvature weights h (_loss_curvature) (N + 2,) of all residuals (the
        prior terms' are 1; see w_bufs)."""
        jac = self.jacobian(d, dist)
        jh = np.multiply(jac, h[:, None], out=self.jw)
        return jh.T @ jac, jac.T @ (w * r)


def _rho_sum_and_weights(loss: str, q: np.ndarray, w_out: np.ndarray, h_out: np.ndarray
                         ) -> float:
    """sum(rho(q)) of scipy's losses (_loss_rho) at q = (residual / f_scale)^2 (N,), with the
    IRLS weights rho'(q) (_loss_weights) written into w_out (N,) and the curvature weights
    (_loss_curvature) into h_out (N,). soft_l1 shares its square root, and sums s - 1 then
    doubles: doubling is exact, so each partial sum of numpy's pairwise sum is the same as for
    2 (s - 1), bit for bit."""
    if loss == "soft_l1":
        s = np.sqrt(1 + q)
        np.divide(1.0, s, out=w_out)
        np.divide(w_out, 1 + q, out=h_out)  # (1 + q)^-3/2
        return 2.0 * np.add.reduce(s - 1)
    w_out[...] = _loss_weights(loss, q)
    h_out[...] = _loss_curvature(loss, q)
    return np.add.reduce(_loss_rho(loss, q))  # rho.sum()


def _robust_lm(x0, args, loss, f_scale, x_scale, max_iter=100):
    """Minimise 0.5 sum f^2 rho((r_i / f)^2) over the 5 circle parameters by Levenberg-Marquardt
    on the robust normal equations (J^T H J + lambda diag) dx = -J^T W r, W = rho'(q), H the
    curvature weights (_loss_curvature: for soft_l1 the loss's own curvature, as scipy's
    least_squares scales its Jacobian, which takes a fifth fewer iterations than IRLS's H = W):
    the same minimiser as scipy's least_squares with that loss (its stationarity condition
    J^T W r = 0), without its per-call overhead (the fit runs several times per observation).
    Returns (x, converged)."""
    prob = _Problem(*args)
    n = prob.n
    x_scale = np.asarray(x_scale, float)
    x_scale_list = x_scale.tolist()
    diag_floor = 1e-12 * (1.0 / x_scale**2)
    f2 = f_scale**2

    def cost_of(r, wh):
        """The cost of residuals r, with the points' gradient and curvature weights written into
        wh's two buffers' first N (wh: one of prob.w_bufs)."""
        rho_sum = _rho_sum_and_weights(loss, r[:n] ** 2 / f2, wh[0][:n], wh[1][:n])
        return 0.5 * (f2 * rho_sum + r[n] ** 2 + r[n + 1] ** 2)

    x = np.asarray(x0, float).copy()
    r, d, dist = prob.residuals(x)
    wq, w_trial = prob.w_bufs
    cost = cost_of(r, wq)
    lam = 1e-3
    for _ in range(max_iter):
        # the Jacobian only at accepted points that are not the last (a rejected step or the
        # converged point never uses it)
        a, g = prob.linearise(r, d, dist, *wq)
        diag = np.maximum(a.diagonal(), diag_floor)
        while True:
            # LAPACK's gesv, what np.linalg.solve calls, without its checks (~5 us a call);
            # info > 0: singular. The step is -dx: x - dx is x + (-dx) bit for bit
            damped = a.copy()
            damped.flat[::6] += lam * diag
            dx, info = dgesv(damped, g, overwrite_a=True)[2:]
            if info != 0:
                lam *= 10
                if lam > 1e12:
                    return x, False
                continue
            x_new = x - dx
            r_new, d_new, dist_new = prob.residuals(x_new)
            cost_new = cost_of(r_new, w_trial)
            if math.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10
            if lam > 1e12:
                return x, bool(np.isfinite(x).all())
        # scipy's default tolerances (ftol = xtol = 1e-8)
        done = cost - cost_new <= 1e-8 * max(cost, 1e-300) or all(
            abs(step) <= 1e-8 * (abs(xi) + si)
            for step, xi, si in zip(dx.tolist(), x.tolist(), x_scale_list, strict=True))
        x, r, d, dist, cost = x_new, r_new, d_new, dist_new, cost_new
        wq, w_trial = w_trial, wq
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


def _loss_curvature(loss: str, q: np.ndarray) -> np.ndarray:
    """Curvature weights of the Gauss-Newton Hessian J^T diag(h) J of the robust cost at q =
    (residual / f_scale)^2: rho'(q) + 2 q rho''(q) for soft_l1 ((1 + q)^-3/2, positive
    everywhere). For huber, cauchy and arctan that term vanishes or turns negative beyond q = 1
    (scipy floors it at machine epsilon inside a trust region, which the diagonal damping here
    does not replace: a fit whose points are mostly beyond q = 1 would stall), so those keep the
    IRLS weights rho'(q), as linear does (both 1 there)."""
    if loss == "soft_l1":
        return (1 + q) ** -1.5
    return _loss_weights(loss, q)
