"""edge.measure.arrays and the fast paths of the circle fits give numpy's numbers (bit for bit
where they replace a numpy call: the measurement's outputs must not change with them)."""

from __future__ import annotations

import numpy as np
import pytest

from edge.measure import arrays
from edge.measure.lm import _point_residuals_jacobian, _Problem

RNG = np.random.default_rng(7)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("n", [1, 2, 3, 8, 51, 200])
def test_median_and_norm_are_numpys(n: int) -> None:
    for _ in range(50):
        x = RNG.normal(0, 3, n)
        assert _same(arrays.median(x), np.median(x))
        assert _same(arrays.norm(x), np.linalg.norm(x))
    x = RNG.normal(0, 3, n)
    x[RNG.integers(0, n)] = np.nan
    assert np.isnan(arrays.median(x)) and np.isnan(np.median(x))


def test_the_solvers_residuals_and_jacobian_are_the_exact_ones_up_to_rounding() -> None:
    n = 40
    xy = RNG.normal(0, 0.2, (n, 2)) + np.array([3.0, 1.0])
    dz = RNG.uniform(-0.2, 0.2, n)
    sig = RNG.uniform(0.005, 0.02, n)
    off = RNG.uniform(0, 0.003, n)
    p = np.array([3.01, 0.99, 0.15, 0.02, -0.03])
    prior = 0.1
    # the model written out: radial distance from the leaning axis, and its derivatives
    d = xy - p[:2] - np.outer(dz, p[3:5])
    h = np.hypot(d[:, 0], d[:, 1])
    r_ref = np.concatenate([(h - p[2] - off) / sig, p[3:5] / prior])
    u = d / h[:, None] / sig[:, None]
    jac_ref = np.zeros((n + 2, 5))
    jac_ref[:n] = np.column_stack([-u[:, 0], -u[:, 1], -1 / sig, -u[:, 0] * dz, -u[:, 1] * dz])
    jac_ref[n, 3] = jac_ref[n + 1, 4] = 1 / prior
    prob = _Problem(xy, dz, sig, prior, off)
    r, dd, dist = prob.residuals(p)
    jac = prob.jacobian(dd, dist)
    assert np.allclose(r, r_ref, rtol=1e-12, atol=1e-12)
    assert np.allclose(jac, jac_ref, rtol=1e-12, atol=1e-12)
    rn, jac2 = _point_residuals_jacobian(p, xy, dz, sig, prior, off)
    assert np.allclose(rn, r_ref[:n], rtol=1e-12, atol=1e-12)
    assert np.allclose(jac2, jac_ref, rtol=1e-12, atol=1e-12)
