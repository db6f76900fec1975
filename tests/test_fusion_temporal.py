"""The paper's temporal filters, checked against their recursions written out here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.synthetic import T0_NS, observation
from edge.fusion.temporal import DbhSeries, apply_filter, compare_filters

sequences = st.lists(
    st.floats(min_value=5.0, max_value=120.0, allow_nan=False), min_size=1, max_size=40
)


def _ema(values, alpha=0.3):
    s = values[0]
    for z in values[1:]:
        s = alpha * z + (1 - alpha) * s
    return s


def _kalman_perimeter_m(values_cm, p=0.01, q=0.001, r=0.0025):
    zs = [math.pi * v / 100.0 for v in values_cm]
    x = zs[0]
    for z in zs[1:]:
        p = p + q
        k = p / (p + r)
        x = x + k * (z - x)
        p = (1 - k) * p
    return x * 100.0 / math.pi


@settings(max_examples=30, deadline=None)
@given(sequences)
def test_filters_follow_their_definitions(values):
    v = np.array(values)
    s = np.full(v.size, 1.0)
    assert apply_filter("mean", v, s)[0] == pytest.approx(sum(values) / len(values))
    assert apply_filter("median", v, s)[0] == pytest.approx(float(np.median(v)))
    assert apply_filter("ema", v, s)[0] == pytest.approx(_ema(values))
    assert apply_filter("kalman_paper", v, s)[0] == pytest.approx(_kalman_perimeter_m(values))


def test_random_variances_are_those_of_the_weights():
    rng = np.random.default_rng(2)
    v = 30.0 + rng.normal(0, 1.0, size=(20000, 25))
    sig = np.ones(25)
    for name in ("mean", "ema", "kalman_paper", "median"):
        est = np.array([apply_filter(name, row, sig)[0] for row in v[:4000]])
        _, var = apply_filter(name, v[0], sig)
        assert np.var(est) == pytest.approx(var, rel=0.1), name


def test_unknown_filter_and_empty_sequence_are_errors():
    with pytest.raises(ValueError, match="unknown temporal filter"):
        apply_filter("kalmann", np.ones(3), np.ones(3))
    with pytest.raises(ValueError):
        apply_filter("mean", np.array([]), np.array([]))


def test_compare_filters_against_truth():
    series = [
        DbhSeries(1, np.array([10.0, 12.0, 14.0]), np.ones(3), fused_cm=12.0, true_cm=13.0),
        DbhSeries(2, np.array([20.0, 20.0, 26.0]), np.ones(3), fused_cm=21.0, true_cm=20.0),
        DbhSeries(3, np.array([30.0]), np.ones(1), fused_cm=30.0, true_cm=None),
    ]
    out = compare_filters(series)
    assert set(out) == {"fusion", "mean", "median", "ema", "kalman_paper"}
    assert out["fusion"]["n"] == 2
    assert out["fusion"]["mae_cm"] == pytest.approx(1.0)
    assert out["fusion"]["bias_cm"] == pytest.approx(0.0)
    assert out["mean"]["mae_cm"] == pytest.approx((1.0 + 2.0) / 2)
    assert out["median"]["bias_cm"] == pytest.approx((-1.0 + 0.0) / 2)
    assert out["mean"]["mad_vs_fusion_cm"] == pytest.approx((0.0 + 1.0 + 0.0) / 3)


def test_a_selected_filter_gives_the_reported_dbh():
    values = [30.0, 31.0, 29.0, 36.0, 30.5]
    trees = {}
    for name in ("fusion", "median", "ema"):
        treemap = TreeMap(FusionConfig(dbh_filter=name))
        for k, d in enumerate(values):
            treemap.update([observation(T0_NS + k * 10**8, 1.0, 1.0, d)])
        (trees[name],) = treemap.trees()
    assert trees["median"].dbh_cm == pytest.approx(30.5)
    assert trees["ema"].dbh_cm == pytest.approx(_ema(values))
    assert trees["fusion"].dbh_cm != pytest.approx(trees["median"].dbh_cm)
    # the systematic floor (0.5 cm) stays under every filter
    assert all(t.sigma_dbh_cm > 0.5 for t in trees.values())
