"""edge.measure.arrays and the fast paths of the circle fits give numpy's numbers (bit for bit
where they replace a numpy call: the measurement's outputs must not change with them)."""

from __future__ import annotations

import numpy as np
import pytest

from edge.measure import arrays
from edge.measure.circle import fit_robust
from edge.measure.cluster import main_cluster
from edge.measure.lm import (
    _loss_curvature,
    _loss_rho,
    _loss_weights,
    _point_residuals_jacobian,
    _Problem,
    _rho_sum_and_weights,
)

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


@pytest.mark.parametrize("loss", ["soft_l1", "linear", "huber", "cauchy", "arctan"])
def test_the_solvers_loss_sum_and_weights_are_the_general_ones(loss: str) -> None:
    for n in (1, 7, 50, 333):
        q = (RNG.standard_t(2, n) / 2) ** 2  # heavy tails: some points far out
        w, h = np.full(n + 2, -1.0), np.full(n + 2, -1.0)
        total = _rho_sum_and_weights(loss, q, w[:n], h[:n])
        assert _same(total, np.add.reduce(_loss_rho(loss, q)))  # soft_l1: 2 sum(s - 1)
        assert _same(w[:n], _loss_weights(loss, q)) and (w[n:] == -1.0).all()
        assert np.allclose(h[:n], _loss_curvature(loss, q), rtol=1e-14) and (h[n:] == -1.0).all()
        if loss == "soft_l1":  # rho' + 2 q rho'' of rho = 2 (sqrt(1 + q) - 1)
            assert np.allclose(h[:n], 1 / np.sqrt(1 + q) - q / (1 + q) ** 1.5, rtol=1e-12)


def test_a_scalar_extra_sigma_is_the_same_as_a_full_one() -> None:
    n = 60
    ang = RNG.uniform(-1.2, 1.2, n)
    xy = np.column_stack([4 + 0.2 * np.cos(ang), 0.2 * np.sin(ang)]) + RNG.normal(0, 0.003, (n, 2))
    z = RNG.uniform(1.2, 1.4, n)
    kw = dict(range_sigma_m=0.01, angle_sigma_rad=0.001, groups=RNG.integers(-1, 2, n))
    a, keep_a = fit_robust(xy, z, 1.3, np.zeros((n, 2)), extra_sigma=np.float64(0.004), **kw)
    b, keep_b = fit_robust(xy, z, 1.3, np.zeros((n, 2)), extra_sigma=np.full(n, 0.004), **kw)
    assert _same(keep_a, keep_b)
    for f in ("params", "cov", "cov_nominal", "cov_common", "residuals", "weights"):
        assert _same(getattr(a, f), getattr(b, f)), f


def test_main_cluster_takes_the_largest_component_lowest_first_on_a_tie() -> None:
    line = np.column_stack([np.arange(5) * 0.05, np.zeros(5)])
    two = np.concatenate([line, line + np.array([1.0, 0.0]), line[:3] + np.array([0.0, 2.0])])
    i = np.arange(13)
    assert _same(main_cluster(two, 0.06), i < 5)  # sizes 5, 5, 3: the first of the two 5s
    assert _same(main_cluster(two[::-1], 0.06), (i >= 3) & (i < 8))  # sizes 3, 5, 5
    assert _same(main_cluster(np.zeros((0, 2)), 0.1), np.zeros(0, dtype=bool))


@pytest.mark.parametrize("max_fits", [1, 3])
def test_a_fit_without_its_inlier_mask_is_the_same_fit(max_fits: int) -> None:
    n = 80
    ang = RNG.uniform(-1.0, 1.0, n)
    xy = np.column_stack([3 + 0.15 * np.cos(ang), 1 + 0.15 * np.sin(ang)])
    xy[:8] += 0.05  # mixed pixels: the refits change the inlier set
    xy += RNG.normal(0, 0.003, (n, 2))
    z = RNG.uniform(1.2, 1.4, n)
    kw = dict(range_sigma_m=0.01, angle_sigma_rad=0.001, max_fits=max_fits)
    a, keep = fit_robust(xy, z, 1.3, np.zeros((n, 2)), **kw)
    b, none = fit_robust(xy, z, 1.3, np.zeros((n, 2)), inliers=False, **kw)
    assert keep is not None and keep.shape == (n,) and none is None
    for f in ("params", "cov", "cov_nominal", "cov_common", "residuals", "weights"):
        assert _same(getattr(a, f), getattr(b, f)), f
