"""Reconciliation of candidate estimates (edge.measure.reconcile): the paper's rule and the default
chi-square gate, on the paper's own example and on consistent and correlated candidates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.measure.errors import MeasureError
from edge.measure.reconcile import reconcile, reconcile_chi2, reconcile_paper

PAPER = (["circle", "extreme"], np.array([30.25, 55.85]), np.array([0.58, 0.41]))


def test_paper_example_is_not_merged_by_the_default_gate():
    names, values, sigmas = PAPER
    rec = reconcile(names, values, np.diag(sigmas**2))
    assert len(rec.used) == 1 and len(rec.rejected) == 1
    assert rec.value in (30.25, 55.85)
    # the two disagree by 36 sigma: no average between them may come out
    assert not 31 < rec.value < 55
    assert rec.sigma in (pytest.approx(0.58), pytest.approx(0.41))


def test_paper_example_is_not_merged_by_the_paper_rule_either():
    names, values, sigmas = PAPER
    rec = reconcile_paper(names, values, sigmas)
    assert rec.used == ("extreme",) and rec.rejected == ("circle",)
    assert rec.value == pytest.approx(55.85)


@pytest.mark.parametrize("rule", ["chi2", "paper"])
def test_consistent_candidates_are_merged_by_inverse_variance(rule):
    values, sigmas = np.array([30.25, 30.9]), np.array([0.58, 0.41])
    rec = reconcile(["circle", "extreme"], values, np.diag(sigmas**2), rule=rule)
    w = 1 / sigmas**2
    assert rec.used == ("circle", "extreme") or set(rec.used) == {"circle", "extreme"}
    assert rec.value == pytest.approx((w * values).sum() / w.sum())
    assert rec.sigma == pytest.approx(np.sqrt(1 / w.sum()))


def test_fully_correlated_errors_are_not_averaged_down():
    cov = np.array([[1.0, 1.0], [1.0, 1.0]]) * 0.5**2 + np.diag([1e-4, 1e-4])
    rec = reconcile_chi2(["a", "b"], np.array([30.0, 30.01]), cov)
    assert rec.sigma == pytest.approx(0.5, rel=0.01)  # not 0.5 / sqrt(2)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_chi2_is_the_generalised_least_squares_statistic(k):
    """The gate's chi-square with correlated candidates is v'C^-1 v - (1'C^-1 v)^2 / 1'C^-1 1,
    the statistic of "all equal" under the full covariance."""
    rng = np.random.default_rng(k)
    for _ in range(20):
        a = rng.normal(size=(k, k))
        cov = a @ a.T + 0.05 * np.eye(k)
        values = 30 + rng.normal(size=k) * 0.3
        inv, one = np.linalg.inv(cov), np.ones(k)
        gls = values @ inv @ values - (one @ inv @ values) ** 2 / (one @ inv @ one)
        stat = reconcile_chi2([str(i) for i in range(k)], values, cov, alpha=1e-12).chi2
        assert stat == pytest.approx(gls, rel=1e-9, abs=1e-9)


def test_chi2_of_strongly_correlated_candidates_does_not_jump_with_rounding():
    """A circle and an extreme-points candidate whose errors are 98 % correlated (a reading of
    the simulator's bench drive): their chi-square is d^2 / var(d), whatever the last bits of
    the covariance (a pseudo-inverse with a cut-off gave up to 17 % more for 3 in 10 roundings
    at the 1e-13 level, and the observation's sigma with it)."""
    values = np.array([40.40573167, 38.70634202])
    cov = np.array([[25.64338353, 22.37464031], [22.37464031, 20.50281546]])
    exact = (values[0] - values[1]) ** 2 / (cov[0, 0] + cov[1, 1] - 2 * cov[0, 1])
    rng = np.random.default_rng(1)
    for _ in range(300):
        c = cov * (1 + 1e-13 * rng.standard_normal())
        v = values * (1 + 1e-13 * rng.standard_normal())
        assert reconcile_chi2(["circle", "extreme"], v, c).chi2 == pytest.approx(exact, rel=1e-8)


def test_chi2_gate_drops_the_outlier_of_three():
    rec = reconcile_chi2(["a", "b", "c"], np.array([30.0, 30.4, 36.0]), np.array([0.5, 0.4, 0.6]))
    assert rec.rejected == ("c",)
    assert set(rec.used) == {"a", "b"}
    assert 30.0 < rec.value < 30.4


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(2, 4),
)
def test_merged_value_stays_between_the_candidates_and_sigma_shrinks(seed, k):
    rng = np.random.default_rng(seed)
    sig = rng.uniform(0.2, 3.0, k)
    values = 30 + rng.normal(0, sig)
    rec = reconcile_chi2([f"c{i}" for i in range(k)], values, np.diag(sig**2))
    used = np.array([int(n[1:]) for n in rec.used])
    assert values[used].min() - 1e-9 <= rec.value <= values[used].max() + 1e-9
    assert rec.sigma <= sig[used].min() + 1e-12
    assert sum(rec.weights.values()) == pytest.approx(1.0)


def test_weight_variances_set_the_weights_but_not_the_gate_or_the_sigma():
    """A caller's weight variances (measure_stem: a tree's view of the candidates) choose the
    combination; the chi-square gate and the sigma stay those of the candidates' covariance."""
    values = np.array([30.0, 31.0, 45.0])
    cov = np.array([[1.0, 0.3, 0.0], [0.3, 0.5, 0.0], [0.0, 0.0, 0.4]])
    plain = reconcile_chi2(["circle", "extreme", "slices"], values, cov)
    wvar = np.array([0.2, 0.6, 1.0])
    rec = reconcile_chi2(["circle", "extreme", "slices"], values, cov, weight_var=wvar)
    assert rec.rejected == plain.rejected == ("slices",) and rec.chi2 == plain.chi2
    w = 1 / wvar[:2] / np.sum(1 / wvar[:2])
    assert [rec.weights[n] for n in rec.used] == pytest.approx(w)
    assert rec.value == pytest.approx(w @ values[:2])
    assert rec.sigma == pytest.approx(np.sqrt(w @ cov[:2, :2] @ w))
    assert rec.value != pytest.approx(plain.value)
    with pytest.raises(MeasureError):
        reconcile_chi2(["a", "b"], values[:2], cov[:2, :2], weight_var=np.array([1.0, 0.0]))
    with pytest.raises(MeasureError):
        reconcile_chi2(["a", "b"], values[:2], cov[:2, :2], weight_var=np.array([1.0]))


def test_gate_false_rejection_rate_matches_alpha():
    rng = np.random.default_rng(3)
    rejected = 0
    n = 2000
    for _ in range(n):
        sig = np.array([0.5, 1.0, 2.0])
        rec = reconcile_chi2(["a", "b", "c"], rng.normal(0, sig), np.diag(sig**2), alpha=0.05)
        rejected += bool(rec.rejected)
    assert 0.035 < rejected / n < 0.065


def test_bad_input_raises_typed_errors():
    with pytest.raises(MeasureError):
        reconcile(["a"], np.array([1.0, 2.0]), np.eye(2))
    with pytest.raises(MeasureError):
        reconcile(["a", "b"], np.array([1.0, np.nan]), np.eye(2))
    with pytest.raises(MeasureError):
        reconcile(["a", "b"], np.array([1.0, 2.0]), np.eye(2), rule="vote")
