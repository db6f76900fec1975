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


def test_group_medians_are_each_groups_median() -> None:
    seg = RNG.integers(0, 9, 300)
    seg[:9] = np.arange(9)  # every segment present, one of them a single value
    seg[seg == 4] = 5
    seg[0] = 4
    values = RNG.normal(0, 2, 300)
    values[np.flatnonzero(seg == 7)[2]] = np.nan
    labels, got = arrays.group_medians(seg, values)
    assert labels.tolist() == list(range(9))
    for k in range(9):
        want = arrays.median(values[seg == k])
        assert (np.isnan(got[k]) and np.isnan(want)) or got[k] == want


def _rings_one_by_one(xy, sensor_xy, rings, centre, range_sigma, div, exit_w, min_pts, occ):
    """The extreme-points rings estimated ring by ring, written out plainly (the oracle of the
    all-rings-at-once _ring_silhouettes)."""
    from edge.measure.extreme import footprint_half_width_m

    out = []
    for ring in np.unique(rings):
        sel = np.flatnonzero(rings == ring)
        if len(sel) < min_pts:
            continue
        s_k = sensor_xy[sel].mean(axis=0)
        v = xy[sel] - s_k
        c = (centre - s_k) / np.linalg.norm(centre - s_k)
        az = np.arctan2(c[0] * v[:, 1] - c[1] * v[:, 0], v @ c)
        step = np.median(np.diff(np.sort(az)))
        rng = np.linalg.norm(v, axis=1)
        r_edge = 0.5 * (rng[az.argmin()] + rng[az.argmax()])
        w_ang = footprint_half_width_m(r_edge, exit_w, div) / r_edge
        half = 0.5 * (az.max() - az.min() + step) - 0.5 * w_ang
        bis = 0.5 * (az.max() + az.min())
        a = az - bis
        central = np.abs(a) < 0.7 * half
        if central.sum() < 2:  # a ring of two or three samples: its range from all of them
            central[:] = True
        if not 0 < half < 1.2:
            continue
        s = np.sin(half)
        d = np.median(rng[central] / (np.cos(a[central])
                                      - np.sqrt(np.maximum(s**2 - np.sin(a[central]) ** 2, 0))))
        rho_f = d * (1 - s)
        r = rho_f * s / (1 - s)
        vo = occ - s_k
        az_o = np.arctan2(c[0] * vo[:, 1] - c[1] * vo[:, 0], vo @ c)
        front = np.linalg.norm(vo, axis=1) < rho_f - 3 * range_sigma
        lo, hi = az.min(), az.max()
        edge = ((az_o > lo - 3 * step) & (az_o < lo + step)) | ((az_o > hi - step)
                                                                 & (az_o < hi + 3 * step))
        if (front & edge).any():
            continue
        u = np.array([c[0] * np.cos(bis) - c[1] * np.sin(bis),
                      c[0] * np.sin(bis) + c[1] * np.cos(bis)])
        out.append((r, *(s_k + (rho_f + r) * u), step, half, rho_f, rho_f + r, central.sum(),
                    w_ang))
    return np.array(out).reshape(-1, 9)


def test_all_rings_at_once_are_the_rings_one_by_one() -> None:
    """The extreme-points rings (edge.measure.extreme._ring_silhouettes, vectorised over the
    rings) against a ring-by-ring computation: the same rings kept, the same estimates up to
    rounding; rings too short and occluded at an edge left out, a ring of three samples (one
    central) kept."""
    from edge.measure.extreme import _ring_silhouettes

    centre, radius = np.array([4.0, 1.0]), 0.17
    xy, sensor, rings = [], [], []
    for ring in range(12):
        s_k = np.array([0.1 * ring - 0.5, -0.2])  # a sensor moving between sweeps
        to_c = centre - s_k
        half = np.arcsin(radius / np.linalg.norm(to_c))
        n = {3: 2, 7: 3}.get(ring, int(RNG.integers(8, 30)))  # ring 3: too short
        # ring 7: three samples whose outer two lie outside the central 70 % (the footprint's
        # widening taken off the silhouette is large against their spacing)
        ang = np.arctan2(to_c[1], to_c[0]) + np.linspace(-half, half, n) * (
            0.3 if ring == 7 else 0.98)
        rho = np.linalg.norm(to_c) - radius + RNG.normal(0, 0.003, n) + 0.01 * np.abs(
            np.linspace(-1, 1, n))
        xy.append(s_k + rho[:, None] * np.c_[np.cos(ang), np.sin(ang)])
        sensor.append(np.tile(s_k, (n, 1)) + RNG.normal(0, 1e-4, (n, 2)))
        rings.append(np.full(n, 10 * ring + 3))
    xy, sensor, rings = np.concatenate(xy), np.concatenate(sensor), np.concatenate(rings)
    # an occluder in front of ring 5's lower edge, as seen from its sensor
    s5 = sensor[rings == 53].mean(axis=0)
    edge5 = xy[rings == 53][0]
    occ = np.array([s5 + 0.6 * (edge5 - s5), [9.0, 9.0]])
    for occluders, kept in ((occ[1:], 12 - 1), (occ, None)):  # ring 3 is too short
        args = (xy, sensor, rings, centre, 0.01, 0.003, 0.0127, 3, occluders)
        got = np.column_stack([np.asarray(v, float).reshape(len(v), -1)
                               for v in _ring_silhouettes(*args)])
        want = _rings_one_by_one(*args)
        # without the occluder all rings long enough are kept; with it, those it hides
        assert len(want) == kept if kept else 0 < len(want) < 12 - 1
        assert got.shape == want.shape
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
