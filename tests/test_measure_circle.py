"""Circle fits of edge.measure.circle: algebraic and geometric fits recover synthetic arcs, the
robust loss ignores mixed pixels, the Jacobian covariance matches a Monte Carlo spread."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.measure.circle import (
    algebraic_fit,
    behind_circle,
    fit_geometric,
    fit_pratt,
    fit_robust,
    fit_taubin,
    radial_point_sigmas,
)
from edge.measure.errors import MeasureError


def arc(cx, cy, r, start, span, n=60):
    t = np.linspace(start, start + span, n)
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-100, 100),
    cy=st.floats(-100, 100),
    r=st.floats(0.03, 0.8),
    start=st.floats(0, 2 * np.pi),
    span_deg=st.floats(60, 360),
    method=st.sampled_from(["kasa", "pratt", "taubin"]),
)
def test_algebraic_fits_recover_exact_arcs(cx, cy, r, start, span_deg, method):
    xy = arc(cx, cy, r, start, np.radians(span_deg))
    fx, fy, fr = algebraic_fit(xy, method)
    assert abs(fr - r) < 1e-5 * max(1.0, abs(cx) + abs(cy))
    assert np.hypot(fx - cx, fy - cy) < 1e-5 * max(1.0, abs(cx) + abs(cy))


def test_algebraic_fits_reject_collinear_points():
    xy = np.column_stack([np.linspace(0, 1, 20), np.linspace(0, 2, 20)])
    for fit in (fit_pratt, fit_taubin):
        with pytest.raises(MeasureError):
            fit(xy)
    for method in ("kasa", "pratt", "taubin"):
        with pytest.raises(MeasureError):
            algebraic_fit(xy, method)
    with pytest.raises(MeasureError):
        algebraic_fit(xy[:2])
    with pytest.raises(MeasureError):
        algebraic_fit(arc(0, 0, 1, 0, 2), "nonsense")


def _taubin_by_generalised_eigenproblem(xy):
    """Taubin's definition (Chernov 2010, 5.9): on centred data, the eigenvector of the
    moments M of (z, x, y, 1) for the smallest non-negative eigenvalue of M a = eta N a, with
    N = diag(4 mean z, 1, 1, 0); the circle of A z + B x + C y + D = 0."""
    mean = xy.mean(axis=0)
    p = xy - mean
    z = (p**2).sum(axis=1)
    design = np.column_stack([z, p, np.ones(len(p))])
    vals, vecs = scipy.linalg.eig(design.T @ design / len(p), np.diag([4 * z.mean(), 1, 1, 0]))
    vals = np.real(vals)
    ok = np.isfinite(vals) & (vals > -1e-12)
    k = np.flatnonzero(ok)[np.argmin(vals[ok])]
    a, b, c, d = np.real(vecs[:, k])
    cx, cy = -b / (2 * a), -c / (2 * a)
    return cx + mean[0], cy + mean[1], np.sqrt((b * b + c * c - 4 * a * d) / (4 * a * a))


@pytest.mark.parametrize("r, span_deg, noise", [(0.1, 90, 0.005), (0.3, 150, 0.01),
                                                (0.05, 300, 0.003), (0.2, 60, 0.02)])
def test_taubin_svd_form_is_the_generalised_eigenproblem_solution(r, span_deg, noise):
    """fit_taubin (Chernov's SVD form) gives the circle of Taubin's generalised eigenproblem on
    noisy, partial arcs, where the fits differ from the true circle and from each other's
    approximations (Kasa's is far off on the short arcs)."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        xy = arc(5.0, -3.0, r, rng.uniform(0, 2 * np.pi), np.radians(span_deg), n=40)
        xy += rng.normal(0, noise, xy.shape)
        reference = np.array(_taubin_by_generalised_eigenproblem(xy))
        assert np.abs(np.array(fit_taubin(xy)) - reference).max() < 1e-9


@pytest.mark.parametrize("r, span_deg", [(0.1, 90), (0.05, 180), (0.2, 120), (0.4, 300)])
def test_geometric_fit_covariance_matches_its_errors_on_noisy_arcs(r, span_deg):
    """Over 400 noisy arcs (5 mm radial noise, 80 points) the centre's and radius's errors in
    units of the fit's sigmas have a spread of 1 (measured 0.93-1.01) and few beyond 3. Not on
    arcs much shorter than 15 cm (30 noise sigmas): at r = 5 cm, 90 deg the spread is 1.12-1.20
    (the linearised covariance understates the error there; a per-arc 5-sigma property test
    found such an arc at r = 5.47 cm). The pipeline's DBH sigma carries more than this term (its
    calibration: tests/test_measure_calibration.py)."""
    z = []
    for seed in range(400):
        rng = np.random.default_rng(seed)
        sigma = 0.005
        xy = arc(3.0, -2.0, r, rng.uniform(0, 6.3), np.radians(span_deg), n=80)
        normal = (xy - [3.0, -2.0]) / r
        xy = xy + rng.normal(0, sigma, len(xy))[:, None] * normal
        fit = fit_geometric(xy, np.zeros(len(xy)), 0.0, fit_taubin(xy), np.full(len(xy), sigma))
        sd = np.sqrt(np.diag(fit.cov))
        z.append([(fit.centre[0] - 3.0) / sd[0], (fit.centre[1] + 2.0) / sd[1],
                  (fit.radius - r) / sd[2]])
    z = np.array(z)
    assert np.all((z.std(axis=0) > 0.85) & (z.std(axis=0) < 1.15)), z.std(axis=0)
    assert np.all(np.mean(np.abs(z) > 3, axis=0) <= 0.01)


@pytest.mark.parametrize("r, span_deg", [(0.15, 60), (0.10, 90)])
def test_a_short_arc_overestimates_the_radius_by_about_its_variance_over_r(r, span_deg):
    """The bias the circle candidates take off (MeasureConfig.short_arc_debias, tested in
    tests/test_measure_candidates.py) and measure_stem's weights book as systematic
    (Candidate.var_bias): over 300 noisy short arcs (1 cm noise) the mean radius error is
    positive beyond its standard error, so a tree's many readings of one view do not average it
    away, and of the order of cov_rr / R (measured 1.7-1.9 x the median cov_rr / R; at 90 deg on
    15 cm the bias is within two standard errors)."""
    err, pred = [], []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        xy = arc(3.0, -2.0, r, rng.uniform(0, 6.3), np.radians(span_deg), n=80)
        xy = xy + rng.normal(0, 0.01, len(xy))[:, None] * (xy - [3.0, -2.0]) / r
        fit = fit_geometric(xy, np.zeros(len(xy)), 0.0, fit_taubin(xy), np.full(len(xy), 0.01))
        err.append(fit.radius - r)
        pred.append(fit.cov[2, 2] / fit.radius)
    err = np.array(err)
    assert err.mean() > 2 * err.std() / np.sqrt(len(err))
    assert 0.5 < err.mean() / np.median(pred) < 3.0


def test_robust_fit_ignores_mixed_pixels_a_plain_fit_does_not():
    sensor = np.array([-5.0, 0.0])
    r = 0.2
    err_robust, err_plain, bad_kept = [], [], []
    for seed in range(7):
        rng = np.random.default_rng(seed)
        xy = arc(0, 0, r, np.radians(95), np.radians(170), n=80)
        xy += rng.normal(0, 0.01, xy.shape)
        # mixed pixels (11 %): edge returns and a few others 0.1..1 m further along their rays
        bad = np.r_[0:3, 77:80, 20, 40, 60]
        rays = (xy[bad] - sensor) / np.linalg.norm(xy[bad] - sensor, axis=1)[:, None]
        xy[bad] += rays * rng.uniform(0.1, 1.0, len(bad))[:, None]
        z = np.zeros(len(xy))
        fit, inliers = fit_robust(xy, z, 0.0, np.tile(sensor, (len(xy), 1)),
                                  range_sigma_m=0.01, angle_sigma_rad=0.002)
        plain = fit_geometric(xy, z, 0.0, fit_taubin(xy), np.full(len(xy), 0.01), loss="linear")
        err_robust.append(abs(fit.radius - r) + np.linalg.norm(fit.centre))
        err_plain.append(abs(plain.radius - r) + np.linalg.norm(plain.centre))
        bad_kept.append(inliers[bad].sum())
    assert np.median(err_robust) < 0.015
    assert np.median(err_plain) > 0.1
    assert np.median(bad_kept) <= 1


def test_jacobian_covariance_matches_monte_carlo_spread():
    rng = np.random.default_rng(11)
    r, sigma = 0.15, 0.01
    clean = arc(1.0, 2.0, r, np.radians(120), np.radians(140), n=50)
    normal = (clean - [1.0, 2.0]) / r
    z = np.repeat([-0.1, 0.0, 0.1], [17, 17, 16])
    sig = np.full(len(clean), sigma)
    errors, covs = [], []
    for _ in range(400):
        # the lean is a random quantity with the fit's prior (sigma 0.1), drawn per stem
        lean = rng.normal(0, 0.1, 2)
        xy = clean + np.outer(z, lean) + rng.normal(0, sigma, len(clean))[:, None] * normal
        fit = fit_geometric(xy, z, 0.0, fit_taubin(xy), sig, loss="linear")
        errors.append(fit.params - [1.0, 2.0, r, *lean])
        covs.append(fit.cov_nominal)
    mc_sd = np.sqrt(np.mean(np.square(errors), axis=0))[:3]
    lin_sd = np.sqrt(np.mean([np.diag(c) for c in covs], axis=0))[:3]
    assert np.all(np.abs(lin_sd / mc_sd - 1) < 0.15), (lin_sd, mc_sd)


def test_point_sigmas_follow_the_ray_geometry():
    sensor = np.array([[-5.0, 0.0]] * 2)
    centre = np.array([0.0, 0.0])
    xy = np.array([[-0.2, 0.0], [0.0, 0.2]])  # the front (ray along the normal), the side
    s = radial_point_sigmas(xy, sensor, centre, range_sigma_m=0.03, angle_sigma_rad=0.001)
    assert s[0] == pytest.approx(0.03, rel=0.01)
    assert s[1] < 0.01  # at the silhouette only the angle noise moves a point radially


def test_bad_arrays_raise_typed_errors():
    with pytest.raises(MeasureError):
        fit_taubin(np.array([[0.0, np.nan], [1, 1], [2, 0]]))
    with pytest.raises(MeasureError):
        fit_taubin(np.zeros((5, 3)))


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "cauchy", "linear"])
def test_the_solver_reaches_the_robust_cost_minimum(loss):
    """The leaning-circle fit ends at the minimum of its robust cost, 0.5 (f^2 sum rho(r_i^2 /
    f^2) + the lean-prior terms), that a general minimiser (BFGS) finds from the same start, on
    partial arcs with mixed pixels: its normal equations (the loss's curvature included, as in
    scipy's least_squares) solve that problem."""
    from scipy.optimize import minimize

    from edge.measure.lm import _loss_rho, _Problem

    rng = np.random.default_rng(5)
    f = 2.0
    for trial in range(10):
        r = rng.uniform(0.08, 0.35)
        xy = arc(2.0, 1.0, r, rng.uniform(0, 6.3), np.radians(rng.uniform(100, 220)), n=50)
        z = rng.uniform(-0.1, 0.1, len(xy))
        xy = xy + np.outer(z, rng.normal(0, 0.03, 2)) + rng.normal(0, 0.004, xy.shape)
        bad = rng.choice(len(xy), 5, replace=False)  # mixed pixels, 2-20 cm behind the stem
        xy[bad] += (xy[bad] - (2.0, 1.0)) / r * rng.uniform(0.02, 0.2, (5, 1))
        sig = rng.uniform(0.003, 0.006, len(xy))
        # a start in the circle's basin (far from it the robust cost also falls towards a line,
        # which is why fit_robust starts from MSAC): the true circle, 1 cm off
        init = (2.0 + rng.normal(0, 0.01), 1.0 + rng.normal(0, 0.01), r + rng.normal(0, 0.01))
        fit = fit_geometric(xy, z, 0.0, init, sig, loss=loss, f_scale_sigmas=f)
        prob, n = _Problem(xy, z, sig, 0.1, np.zeros(len(xy))), len(xy)

        def cost(p, prob=prob, n=n):
            res = prob.residuals(np.asarray(p, float))[0]
            return 0.5 * (f**2 * _loss_rho(loss, res[:n] ** 2 / f**2).sum()
                          + res[n] ** 2 + res[n + 1] ** 2)

        best = minimize(cost, np.r_[init, 0.0, 0.0], method="BFGS", options={"gtol": 1e-9})
        # the solver stops at scipy's ftol, a relative cost change of 1e-8
        assert cost(fit.params) <= best.fun * (1 + 1e-7), (trial, cost(fit.params), best.fun)
        assert np.allclose(fit.params, best.x, atol=1e-4), (trial, fit.params - best.x)


def test_the_plain_circle_fit_is_the_papers_baseline():
    """plain_circle_fit (the residual-learning paper's uncorrected fit): exact on a clean arc,
    and pulled outward by one-sided mixed pixels where the pipeline's robust fit is not."""
    from edge.measure.circle import plain_circle_fit

    xy = arc(3.0, -1.0, 0.2, 0.4, np.radians(130))
    assert np.allclose(plain_circle_fit(xy), (3.0, -1.0, 0.2), atol=1e-9)
    rng = np.random.default_rng(3)
    sensor = np.array([-5.0, 0.0])
    xy = arc(0, 0, 0.2, np.radians(110), np.radians(140), n=80) + rng.normal(0, 0.005, (80, 2))
    bad = np.r_[0:4, 76:80]  # both silhouette edges
    rays = (xy[bad] - sensor) / np.linalg.norm(xy[bad] - sensor, axis=1)[:, None]
    xy[bad] += rays * rng.uniform(0.05, 0.3, len(bad))[:, None]
    robust, _ = fit_robust(xy, np.zeros(80), 0.0, np.tile(sensor, (80, 1)),
                           range_sigma_m=0.005, angle_sigma_rad=0.002)
    assert abs(robust.radius - 0.2) < 0.01
    assert plain_circle_fit(xy)[2] - 0.2 > 0.02


def test_points_behind_a_stem_as_its_sensor_sees_it_are_flagged():
    """behind_circle: of points all round a leaning circle, exactly those its sensor's rays reach
    only through the stem (the ray meets the circle nearer first) are flagged, the visible side
    is not; the leaning axis is followed with height, each point is judged from its own sensor,
    and a tolerance keeps the samples just beyond the tangent points."""
    r = 0.2
    z = np.repeat([-0.3, 0.0, 0.3], 360)
    t = np.tile(np.radians(np.arange(360) + 0.5), 3)
    fit = fit_geometric(arc(0.0, 0.0, r, 0.0, 2 * np.pi, 90), np.zeros(90), 0.0, (0, 0, r),
                        np.full(90, 0.01))
    fit = dataclasses.replace(fit, params=np.array([0.0, 0.0, r, 0.2, 0.1]))
    centre = z[:, None] * np.array([0.2, 0.1])
    xy = centre + r * np.column_stack([np.cos(t), np.sin(t)])
    for sensor_xy in ([5.0, 0.0], [-3.0, 4.0]):
        sensor = np.broadcast_to(sensor_xy, xy.shape)
        # the ray sensor -> point first meets the circle at the nearer root of |s + u d - c| = r
        d = xy - sensor
        length = np.linalg.norm(d, axis=1)
        u = d / length[:, None]
        b = np.sum(u * (sensor - centre), axis=1)
        first = -b - np.sqrt(b * b - (np.sum((sensor - centre) ** 2, axis=1) - r * r))
        hidden = first < length - 1e-6
        assert np.array_equal(behind_circle(fit, xy, z, sensor, 0.0), hidden)
        assert 0.5 < hidden.mean() < 0.55  # 5 m away a 0.2 m stem shows 47 % of its girth
        near_tangent = np.abs(np.sum((xy - centre) * (sensor - centre), axis=1)
                              / np.linalg.norm(sensor - centre, axis=1) - r * r
                              / np.linalg.norm(sensor - centre, axis=1)) < 0.05
        assert not (behind_circle(fit, xy, z, sensor, 0.05) & near_tangent).any()
