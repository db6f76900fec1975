"""The circle candidates of edge.measure.candidates: a short arc's radius bias is taken off."""

from __future__ import annotations

import numpy as np
import pytest

from edge.measure.candidates import circle_candidate
from edge.measure.circle import fit_geometric, fit_taubin
from edge.measure.config import MeasureConfig


def _short_arc_errors(r, span_deg, noise, n, debias, trials=400):
    """(radius errors, centre errors along the arc's outward middle normal) in m of the circle
    candidate over ``trials`` noisy arcs (radial Gaussian noise), centre (3, -2)."""
    dr, dc = [], []
    for seed in range(trials):
        rng = np.random.default_rng(seed)
        start = rng.uniform(0, 2 * np.pi)
        t = np.linspace(start, start + np.radians(span_deg), n)
        normal = np.column_stack([np.cos(t), np.sin(t)])
        xy = [3.0, -2.0] + (r + rng.normal(0, noise, n))[:, None] * normal
        fit = fit_geometric(xy, np.zeros(n), 0.0, fit_taubin(xy), np.full(n, noise))
        cand = circle_candidate("circle", fit, noise, debias)
        mid = start + np.radians(span_deg) / 2
        dr.append(cand.dbh_cm / 200 - r)
        dc.append((cand.centre - [3.0, -2.0]) @ [np.cos(mid), np.sin(mid)])
    return np.array(dr), np.array(dc)


@pytest.mark.parametrize("r, span_deg, noise, n",
                         [(0.10, 90, 0.01, 40), (0.15, 90, 0.02, 80), (0.10, 120, 0.02, 30)])
def test_the_circle_candidate_takes_off_a_short_arcs_radius_and_centre_bias(r, span_deg, noise,
                                                                            n):
    """Over 400 noisy short arcs the fitted radius runs high (4.7-5.3 standard errors) and the
    centre sits behind the arc (4.3-4.8); the default debias leaves at most a third of either
    (measured 0.12-0.29 of the radius bias, 0.02-0.23 of the centre's) and cuts the radius rms
    (26 -> 20, 59 -> 43, 81 -> 31 mm)."""
    raw_r, raw_c = _short_arc_errors(r, span_deg, noise, n, debias=0.0)
    new_r, new_c = _short_arc_errors(r, span_deg, noise, n, MeasureConfig().short_arc_debias)
    assert raw_r.mean() > 4 * raw_r.std() / np.sqrt(len(raw_r))
    assert raw_c.mean() < -4 * raw_c.std() / np.sqrt(len(raw_c))
    assert abs(new_r.mean()) < raw_r.mean() / 3
    assert abs(new_c.mean()) < -raw_c.mean() / 3
    assert np.sqrt(np.mean(new_r**2)) < np.sqrt(np.mean(raw_r**2))


def test_the_debias_leaves_a_well_covered_circle_alone():
    """On a half circle of 100 points the correction is under a tenth of the radius sigma."""
    r, n, noise = 0.3, 100, 0.01
    t = np.linspace(0, np.pi, n)
    xy = r * np.column_stack([np.cos(t), np.sin(t)])
    xy += np.random.default_rng(0).normal(0, noise, n)[:, None] * xy / r
    fit = fit_geometric(xy, np.zeros(n), 0.0, fit_taubin(xy), np.full(n, noise))
    raw = circle_candidate("circle", fit, noise, 0.0)
    new = circle_candidate("circle", fit, noise, MeasureConfig().short_arc_debias)
    assert 0 < raw.dbh_cm - new.dbh_cm < 0.1 * 200 * np.sqrt(fit.cov[2, 2])
    assert new.var_lidar == raw.var_lidar and new.var_bias == raw.var_bias
