"""edge.measure.arrays and the fast paths of the circle fits give numpy's numbers (bit for bit
where they replace a numpy call: the measurement's outputs must not change with them)."""

from __future__ import annotations

import numpy as np
import pytest

from edge.measure import arrays
from edge.measure.lm import _jacobian, _res_jac, _residuals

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
    r, jac = _res_jac(p, xy, dz, sig, 0.1, off)
    assert np.allclose(r, _residuals(p, xy, dz, sig, 0.1, off), rtol=1e-12, atol=1e-12)
    assert np.allclose(jac, _jacobian(p, xy, dz, sig, 0.1, off), rtol=1e-12, atol=1e-12)
    assert jac.flags.c_contiguous and jac.shape == (n + 2, 5)
