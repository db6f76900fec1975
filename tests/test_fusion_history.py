"""A tree's observation history stays bounded however long the tree is seen, and what the map
reads from it (the GNSS averaging factor, the drift's correlation time, the reported sigmas)
stays what the whole sequence gives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from edge.fusion import history as history_module
from edge.fusion.config import FusionConfig
from edge.fusion.drift import gm_average_factor
from edge.fusion.history import MAX_ENTRIES, History
from edge.fusion.synthetic import T0_NS, observation
from edge.fusion.treemap import TreeMap


def test_a_short_history_keeps_every_observation_in_time_order():
    rng = np.random.default_rng(1)
    t = rng.permutation(np.arange(40, dtype=np.int64) * 100_000_000) + T0_NS
    values, sigmas = rng.normal(30.0, 1.0, 40), rng.uniform(0.5, 2.0, 40)
    h = History.first(int(t[0]), values[0], sigmas[0])
    for k in range(1, 40):  # out of order on purpose
        h.add(int(t[k]), values[k], sigmas[k])
    order = np.argsort(t)
    assert np.array_equal(h.t_ns, t[order])
    assert np.array_equal(h.values_cm, values[order])
    assert np.array_equal(h.sigmas_cm, sigmas[order])
    assert np.array_equal(h.counts, np.ones(40))


def test_a_long_history_is_bounded_and_keeps_the_weighted_mean_and_the_span():
    rng = np.random.default_rng(2)
    n = 20 * MAX_ENTRIES
    t = T0_NS + np.arange(n, dtype=np.int64) * 500_000_000 + rng.integers(0, 50_000_000, n)
    values, sigmas = rng.normal(30.0, 1.0, n), rng.uniform(0.5, 2.0, n)
    h = History.first(int(t[0]), values[0], sigmas[0])
    for k in range(1, n):
        h.add(int(t[k]), values[k], sigmas[k])
    assert len(h) == MAX_ENTRIES and h.counts.sum() == n
    w = sigmas**-2
    assert np.sum(h.sigmas_cm**-2) == pytest.approx(np.sum(w), rel=1e-12)
    assert np.sum(h.sigmas_cm**-2 * h.values_cm) / np.sum(h.sigmas_cm**-2) == pytest.approx(
        np.sum(w * values) / np.sum(w), rel=1e-12)
    assert t[0] <= h.t_ns[0] and h.t_ns[-1] <= t[-1] and np.all(np.diff(h.t_ns) > 0)
    # an even resolution: no gap between entries beyond twice the mean one
    gaps = np.diff(h.t_ns)
    assert gaps.max() <= 2.0 * (t[-1] - t[0]) / (MAX_ENTRIES - 1)
    # the GNSS averaging factor within exp(+-delta / tau) of the raw sequence's, delta the
    # widest span an entry can have (two neighbouring gaps)
    delta_s = 2.0 * gaps.max() / 1e9
    for tau_s in (20.0, 120.0, 1200.0):
        raw = gm_average_factor(t, tau_s, w)
        kept = gm_average_factor(h.t_ns, tau_s, h.sigmas_cm**-2)
        assert math.exp(-delta_s / tau_s) * raw <= kept <= math.exp(delta_s / tau_s) * raw
    # merging two long histories gives one bounded history of all their observations
    both = h.merged(h)
    assert len(both) == MAX_ENTRIES and both.counts.sum() == 2 * n


def _parked(n_scans: int, seed: int) -> tuple[list, list]:
    """A parked vehicle seeing the same five trees twice a second under a drifting GNSS bias
    (Gauss-Markov, 0.1 m per axis, tau 20 s): the batches and their GNSS-bias covariances."""
    rng = np.random.default_rng(seed)
    truth = np.array([[2.0, 3.0, 25.0], [5.0, -2.0, 40.0], [-3.0, 4.0, 18.0],
                      [6.0, 6.0, 33.0], [-5.0, -4.0, 29.0]])
    phi = math.exp(-0.5 / 20.0)
    bias = lfilter([1.0], [1.0, -phi], rng.normal(0.0, 0.1 * math.sqrt(1 - phi**2),
                                                   (n_scans, 2)), axis=0)
    batches = []
    for k in range(n_scans):
        pos = truth[:, :2] + bias[k] + rng.normal(0.0, 0.015, (5, 2))
        dbh = truth[:, 2] + rng.normal(0.0, 1.0, 5)
        batches.append([observation(T0_NS + k * 500_000_000, pos[i, 0], pos[i, 1], dbh[i],
                                    sigma_pos_random_m=0.015, sigma_pos_systematic_m=0.1,
                                    sigma_dbh_random_cm=1.0) for i in range(5)])
    return batches, [np.eye(2) * 0.1**2] * n_scans


def test_a_parked_map_stays_bounded_and_reports_what_the_whole_sequence_gives(monkeypatch):
    """Ten minutes parked: 1200 observations a tree. The bounded map keeps MAX_ENTRIES a
    tree and reports the same trees as a map that keeps every observation: the same positions
    and DBH (the filter never reads the history), position sigmas within 5 % and the same GNSS
    correlation time within the drift model's grid step."""
    batches, covs = _parked(1200, seed=3)
    bounded = TreeMap(FusionConfig())
    for batch, cov in zip(batches, covs, strict=True):
        bounded.update(batch, cov)
    monkeypatch.setattr(history_module, "MAX_ENTRIES", 10**9)
    whole = TreeMap(FusionConfig())
    for batch, cov in zip(batches, covs, strict=True):
        whole.update(batch, cov)
    assert all(len(t.history) == MAX_ENTRIES for t in bounded.tracks())
    assert all(len(t.history) == 1200 for t in whole.tracks())
    tau_b, tau_w = bounded.gnss_bias_tau_s(), whole.gnss_bias_tau_s()
    assert math.isfinite(tau_w) and abs(math.log(tau_b / tau_w)) <= 0.06  # one grid step
    for a, b in zip(bounded.trees(), whole.trees(), strict=True):
        assert (a.east_m, a.north_m, a.dbh_cm) == (b.east_m, b.north_m, b.dbh_cm)
        assert a.sigma_dbh_cm == b.sigma_dbh_cm
        assert math.sqrt(np.trace(a.cov_en)) == pytest.approx(math.sqrt(np.trace(b.cov_en)),
                                                              rel=0.05)


def test_heterogeneity_is_the_spread_beyond_the_random_sigmas():
    """DerSimonian-Laird tau^2 over 150 readings (sigmas 1-3 cm): under 0.3 cm^2 when the
    readings scatter by their sigmas alone, about 4 cm^2 (measured 4.2) with 2 cm of extra
    spread; 0 below three entries."""
    rng = np.random.default_rng(5)
    t = np.arange(150) * 100_000_000
    sig = rng.uniform(1.0, 3.0, 150)
    honest = History(t, 30.0 + rng.normal(0.0, sig), sig)
    extra = History(t, 30.0 + rng.normal(0.0, sig) + rng.normal(0.0, 2.0, 150), sig)
    assert honest.heterogeneity_cm2() < 0.3
    assert 3.0 < extra.heterogeneity_cm2() < 5.5
    assert History(t[:2], np.array([20.0, 40.0]), np.ones(2)).heterogeneity_cm2() == 0.0
