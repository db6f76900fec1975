"""The Kasa algebraic circle in closed form, shared by the stem finder's cluster checks
(edge.perception) and the fits' initial values (edge.measure.algebraic). Coordinates (N, 2) m in
any horizontal frame."""

from __future__ import annotations

import numpy as np

__all__ = ["kasa_circle"]


def kasa_circle(xy: np.ndarray) -> tuple[float, float, float, float]:
    """Algebraic least-squares circle: (centre x, centre y, radius, residual RMS), metres;
    the radius and RMS infinite for collinear points.

    Least squares of u^2 + v^2 = a u + b v + c on the centred points (u, v): centring makes
    the normal equations block-diagonal, c = mean(u^2 + v^2) and (a, b) from a 2 x 2 solve."""
    x, y = xy[:, 0], xy[:, 1]
    mx, my = x.mean(), y.mean()
    u, v = x - mx, y - my
    b = u * u + v * v
    uu, vv, uv, ub, vb = u @ u, v @ v, u @ v, u @ b, v @ b
    det = uu * vv - uv * uv
    if not det > 1e-12 * (uu + vv) ** 2:
        return float(mx), float(my), float("inf"), float("inf")
    cx, cy = (vv * ub - uv * vb) / (2 * det), (uu * vb - uv * ub) / (2 * det)
    r = float(np.sqrt(b.mean() + cx * cx + cy * cy))
    residual = np.hypot(u - cx, v - cy) - r
    return float(cx + mx), float(cy + my), r, float(np.sqrt(np.mean(residual**2)))
