"""The drifting GNSS bias: its averaging factor, the moments a track keeps, the correlation time
the map reads from its own trees, and honest coverage under RTK-float-like drift."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.drift import DriftMoments, gm_average_factor, map_tau_s, unbooked_bias_var
from edge.fusion.observation import sqrtm_psd
from edge.fusion.synthetic import T0_NS, TrueTree, drive_by, observation
from edge.fusion.track import Track

CHI2_95_2DOF = 5.991464547107979
GNSS_TAU_S = 10.0


def test_average_factor_is_the_mean_of_the_exponential_kernel():
    rng = np.random.default_rng(3)
    t_ns = T0_NS + rng.uniform(0, 40e9, 80).astype(np.int64)
    d_s = np.abs(t_ns[:, None] - t_ns[None, :]) / 1e9
    for tau in (0.3, 4.0, 25.0, 1e4):
        assert gm_average_factor(t_ns, tau) == pytest.approx(np.exp(-d_s / tau).mean(), rel=1e-9)
    taus = np.array([0.3, 4.0, math.inf])
    k = gm_average_factor(t_ns, taus)
    assert k[-1] == 1.0 and k[0] < k[1] < 1.0
    assert gm_average_factor(t_ns, 1e-3) == pytest.approx(1.0 / t_ns.size, rel=1e-3)
    # a long span does not overflow: ten hours of 1 Hz samples against a 10 s tau
    long = T0_NS + np.arange(36_000, dtype=np.int64) * 1_000_000_000
    assert 0.0 < gm_average_factor(long, 10.0) < 1e-3


def _moments(points, r=0.01**2, c=0.1**2, s=0.1**2 + 0.02**2, turns=None):
    turns = [None] * len(points) if turns is None else turns
    m = DriftMoments.first(points[0], np.eye(2) * r, np.eye(2) * c, np.eye(2) * s, turns[0])
    for z, u in zip(points[1:], turns[1:], strict=True):
        m.add(z, np.eye(2) * r, np.eye(2) * c, np.eye(2) * s, u)
    return m


def test_moments_merge_as_if_the_observations_were_one_track_at_any_heading_correction():
    rng = np.random.default_rng(4)
    a = rng.normal(0, 0.2, (30, 2)) + np.array([1000.0, -2000.0])
    b = rng.normal(0, 0.2, (20, 2)) + np.array([1000.3, -2000.1])
    ua, ub = rng.normal(0, 10.0, (30, 2)), rng.normal(0, 10.0, (20, 2))
    ub[::2] = 0.0  # b's even readings were fused with a correction: they keep no turn
    turns_b = [None if k % 2 == 0 else u for k, u in enumerate(ub)]
    merged = _moments(a, turns=ua)
    merged.merge(_moments(b, turns=turns_b))
    whole = _moments(np.vstack([a, b]), turns=[*ua, *turns_b])
    assert merged.n == 50
    np.testing.assert_allclose(merged.mean_c, whole.mean_c)
    for yaw in (0.0, 0.01, -0.03):
        # a reading corrected by yaw sits at z - yaw u (edge.fusion.heading_check.corrected)
        at_yaw = np.vstack([a - yaw * ua, b - yaw * ub])
        assert merged.scatter(yaw) == pytest.approx(whole.scatter(yaw), rel=1e-9)
        assert merged.scatter(yaw) == pytest.approx(at_yaw.var(axis=0).mean(), rel=1e-9)
    assert merged.scatter(0.03) != pytest.approx(merged.scatter(), rel=0.01)


def test_a_tree_whose_scatter_is_only_noise_reads_an_infinite_tau():
    rng = np.random.default_rng(5)
    t_ns = T0_NS + np.arange(40, dtype=np.int64) * 200_000_000
    m = _moments(rng.normal(0, 0.01, (40, 2)))  # 1 cm noise, as the random covariance says
    assert m.informative()
    assert m.tau_s(t_ns) == math.inf
    # a bias that is small against the other systematic parts tells nothing about drift
    quiet = _moments(rng.normal(0, 0.05, (40, 2)), c=0.005**2, s=0.005**2 + 0.02**2)
    assert not quiet.informative()
    assert map_tau_s([(quiet, t_ns, None)]) == math.inf


def test_a_scatter_beyond_all_the_bias_could_give_reads_an_infinite_tau():
    """Observations spread 0.25 m about the tree where the receiver says 0.1 m: no drift speed
    explains that, the sigma is too small. The tree must not read the shortest tau (K near 1/n:
    the bias averaged away), but the conservative infinite one (K = 1)."""
    rng = np.random.default_rng(6)
    t_ns = T0_NS + np.arange(60, dtype=np.int64) * 500_000_000
    wild = _moments(rng.normal(0, 0.25, (60, 2)))
    assert wild.scatter() > 0.1**2 + 0.01**2 and wild.informative()
    assert wild.tau_s(t_ns) == math.inf
    # within what the bias can give, the same spread over a 30 s drift still reads a finite tau
    drifting = _moments(np.cumsum(rng.normal(0, 0.02, (60, 2)), axis=0))
    assert drifting.scatter() < 0.1**2
    assert math.isfinite(drifting.tau_s(t_ns))


def test_fully_correlated_floor_is_the_squared_mean_sigma():
    """Systematic errors sigma_i xi with one xi: the mean carries (mean sigma)^2, less than the
    mean variance when the sigmas differ."""
    config = FusionConfig(confirm_hits=1)
    sigmas = [0.5, 1.0, 2.0, 4.0]
    obs = [
        observation(T0_NS + k * 10**8, 0.0, 0.0, 30.0, sigma_dbh_random_cm=1.0,
                    sigma_dbh_systematic_cm=s, sigma_pos_systematic_m=s / 100)
        for k, s in enumerate(sigmas)
    ]
    track = Track.start(1, obs[0], config)
    for o in obs[1:]:
        track.update(o, config)
    floor = track.s_systematic
    assert floor[2, 2] == pytest.approx(np.mean(sigmas) ** 2)
    assert floor[2, 2] < np.mean(np.square(sigmas))
    np.testing.assert_allclose(floor[:2, :2], np.eye(2) * (np.mean(sigmas) / 100) ** 2)
    a = np.array([[4.0, 1.0], [1.0, 2.0]])
    root = sqrtm_psd(a)
    np.testing.assert_allclose(root @ root, a, atol=1e-12)


def _strip_road(rng: np.random.Generator, n: int) -> list[TrueTree]:
    """n trees 4 m apart (+-1 m) along a strip road east, up to 3 m off its axis, DBH 10-60 cm."""
    return [TrueTree(i + 1, 4.0 * i + rng.uniform(-1.0, 1.0), rng.uniform(-3.0, 3.0),
                     rng.uniform(10.0, 60.0)) for i in range(n)]


def _fused(drive, configs: dict) -> dict:
    """key -> a TreeMap with that FusionConfig, fed the whole drive with its bias covariances."""
    maps = {key: TreeMap(config) for key, config in configs.items()}
    for treemap in maps.values():
        for batch, cov in zip(drive.batches, drive.gnss_bias_cov_en, strict=True):
            treemap.update(batch, cov)
    return maps


@pytest.fixture(scope="module")
def float_drive():
    """150 trees along a 600 m strip road, RTK-float-like drift (15 cm, tau 10 s)."""
    rng = np.random.default_rng(20261214)
    trees = _strip_road(rng, 150)
    drive = drive_by(trees, rng, scan_hz=2.0, gnss_sigma_m=0.15, gnss_tau_s=GNSS_TAU_S)
    with_drift = TreeMap(FusionConfig())
    full_floor = TreeMap(FusionConfig())
    for batch, cov in zip(drive.batches, drive.gnss_bias_cov_en, strict=True):
        with_drift.update(batch, cov)
        full_floor.update(batch)
    return trees, with_drift, full_floor


def _position_coverage(treemap: TreeMap, trees: list[TrueTree]) -> tuple[float, int]:
    """(95 % position coverage, number of distinct true trees matched)."""
    xy = np.array([[t.east_m, t.north_m] for t in trees])
    hits, matched = [], set()
    for est in treemap.trees():
        j = int(np.argmin(np.hypot(xy[:, 0] - est.east_m, xy[:, 1] - est.north_m)))
        matched.add(j)
        d = np.array([est.east_m, est.north_m]) - xy[j]
        hits.append(float(d @ np.linalg.solve(est.cov_en, d)) <= CHI2_95_2DOF)
    return float(np.mean(hits)), len(matched)


def test_drifting_gnss_gives_one_tree_per_stem(float_drive):
    trees, with_drift, _ = float_drive
    reported = len(with_drift.trees())
    _, matched = _position_coverage(with_drift, trees)
    assert matched == len(trees)
    assert reported - matched <= 0.01 * len(trees)  # at most 1 % reported twice


def test_the_map_reads_the_drift_time_from_its_trees(float_drive):
    _, with_drift, full_floor = float_drive
    assert GNSS_TAU_S / 2 <= with_drift.gnss_bias_tau_s() <= GNSS_TAU_S * 2
    assert full_floor.gnss_bias_tau_s() == math.inf  # no bias covariance given: none read


def test_a_receiver_that_tells_its_sigma_is_trusted(float_drive):
    """The drift check never overrules a receiver whose sigma is right (it did not on any of
    the simulator's 25 drives either), though the trees do show the bias's size."""
    _, with_drift, _ = float_drive
    assert with_drift.drift_checked == 0
    assert 0.5 * 0.15**2 <= with_drift.shown_bias_var() <= 2.0 * 0.15**2


def test_a_receiver_that_says_rtk_fixed_while_it_drifts_is_overruled_by_the_trees(caplog):
    """The bias drifts by 15 cm over 10 s, the receiver says 1.1 cm (RTK fixed). Without the
    drift check a stem's readings leave its tree's gate as the bias drifts: 41-53 of 60 stems
    came out twice or more over seeds 1-3, and 12-18 % of the 95 % ellipses held their stem.
    With it the map reads a bias of 11-13 cm from its trees and fuses the readings with that:
    1-2 stems twice, ellipses 0.77-0.95 (seed 2 here: 2 and 0.90)."""
    rng = np.random.default_rng(2)
    trees = _strip_road(rng, 60)
    drive = drive_by(trees, rng, scan_hz=2.0, gnss_sigma_m=0.15, gnss_tau_s=GNSS_TAU_S,
                     reported_gnss_sigma_m=0.011)
    maps = _fused(drive, {on: FusionConfig(drift_check=on) for on in (True, False)})
    checked, trusted = maps[True], maps[False]
    coverage, matched = _position_coverage(checked, trees)
    assert matched == len(trees)
    assert len(checked.trees()) - matched <= 3
    assert coverage >= 0.8, coverage
    assert 0.08**2 <= checked.shown_bias_var() <= 0.25**2
    assert checked.drift_checked > 0.8 * len(drive.batches)
    assert caplog.text.count("the trees show a GNSS bias of") == 1  # once, not every batch
    coverage, matched = _position_coverage(trusted, trees)
    assert len(trusted.trees()) - matched >= 20
    assert coverage < 0.4, coverage
    assert trusted.drift_checked == 0


def test_trees_seen_a_few_times_each_tell_the_drift_check_too():
    """As above, at 0.7 readings a second: a tree is seen at most 12 times (a receiver that says
    RTK fixed, its windows measured a sweep at a time, gave about a reading a second on the
    simulator's drives). With ten readings needed no tree told the map the bias over seeds
    1-6: 9-18 of 60 stems twice, 1-5 % of the ellipses held their stem. With MIN_OBS_FOR_DRIFT
    (6) the check fused 105-149 of about 177 batches with the bias the trees show: 0-3 stems
    twice, ellipses 0.75-0.95 (seed 2 here: 0 and 0.95)."""
    rng = np.random.default_rng(2)
    trees = _strip_road(rng, 60)
    drive = drive_by(trees, rng, scan_hz=0.7, gnss_sigma_m=0.15, gnss_tau_s=GNSS_TAU_S,
                     reported_gnss_sigma_m=0.011)
    checked = _fused(drive, {0: FusionConfig()})[0]
    assert max(t.n_obs for t in checked.reported()) <= 12
    coverage, matched = _position_coverage(checked, trees)
    assert matched >= len(trees) - 1
    assert len(checked.trees()) - matched <= 3
    assert checked.drift_checked > 0.5 * len(drive.batches)
    assert coverage >= 0.8, coverage


def test_trees_fused_before_the_drift_check_took_over_report_the_bias_they_lack():
    """The receiver says RTK fixed while it drifts (as above): the trees seen before the map
    could tell were fused with its 1.1 cm and, left as they are, 6 of their 13 ellipses (seeds
    1-8) hold their stem. The map's view books them the share of the bias the trees show that
    their readings lack (edge.fusion.drift.unbooked_bias_var): 10 of 13. The trees fused with
    the shown bias already get nothing more. (With ten readings a tree before it told the
    drift check, seeds 1-4 alone had 17 such trees: 2 and 14 held their stem.)"""
    early = {True: [], False: []}
    for seed in range(1, 9):
        rng = np.random.default_rng(seed)
        trees = _strip_road(rng, 60)
        drive = drive_by(trees, rng, scan_hz=2.0, gnss_sigma_m=0.15, gnss_tau_s=GNSS_TAU_S,
                         reported_gnss_sigma_m=0.011)
        checked = _fused(drive, {0: FusionConfig()})[0]
        reported = checked.reported()
        view = checked.view(reported)
        xy = np.array([[t.east_m, t.north_m] for t in trees])
        for track in reported:
            lacked = unbooked_bias_var(track.drift, view.gnss_bias_var)
            if not lacked:
                assert np.array_equal(track.estimate(checked.config, view).cov_en, track.estimate(
                    checked.config, replace(view, gnss_bias_var=None)).cov_en)
                continue
            for booked in (True, False):
                est = track.estimate(checked.config,
                                     view if booked else replace(view, gnss_bias_var=None))
                d = np.array([est.east_m, est.north_m]) - xy[np.argmin(
                    np.hypot(xy[:, 0] - est.east_m, xy[:, 1] - est.north_m))]
                early[booked].append(float(d @ np.linalg.solve(est.cov_en, d)) <= CHI2_95_2DOF)
    assert len(early[True]) >= 10
    assert np.mean(early[True]) > 0.7 and sum(early[True]) >= sum(early[False]) + 3, early


def test_drift_model_gives_honest_position_coverage_where_the_full_floor_is_too_wide(float_drive):
    trees, with_drift, full_floor = float_drive
    honest, _ = _position_coverage(with_drift, trees)
    wide, _ = _position_coverage(full_floor, trees)
    assert 0.90 <= honest <= 0.98, honest
    assert wide > 0.98, wide  # a bias taken as constant over a 16 s pass: far too conservative


def test_a_track_restored_without_drift_moments_keeps_the_full_floor(float_drive):
    _, with_drift, _ = float_drive
    tau = with_drift.gnss_bias_tau_s()
    track = next(t for t in with_drift.tracks() if t.drift is not None and t.n_obs > 20)
    averaged = track.floor(tau)
    drift, track.drift = track.drift, None
    try:
        full = track.floor(tau)
    finally:
        track.drift = drift
    np.testing.assert_allclose(full, track.s_systematic)
    assert np.trace(averaged[:2, :2]) < np.trace(full[:2, :2])
    assert averaged[2, 2] == full[2, 2]  # DBH does not depend on the GNSS


def test_a_receiver_that_claims_too_small_a_sigma_is_caught_by_the_readings_spread():
    """The drift is 15 cm but the receiver says 5 cm: the readings of a tree spread more than
    that sigma lets the bias drift, and the position floor takes that spread in. Without it the
    95 % ellipses cover about a third of the trees. (The map's drift check, which reads the
    bias's size from all its trees, is off here: this is the floor alone.)"""
    rng = np.random.default_rng(20261215)
    trees = _strip_road(rng, 150)
    drive = drive_by(trees, rng, scan_hz=2.0, gnss_sigma_m=0.15, gnss_tau_s=GNSS_TAU_S,
                     reported_gnss_sigma_m=0.05)
    maps = _fused(drive, {on: FusionConfig(position_scatter_floor=on, drift_check=False)
                          for on in (True, False)})
    floored, _ = _position_coverage(maps[True], trees)
    plain, _ = _position_coverage(maps[False], trees)
    assert plain < 0.5, plain
    assert floored > plain + 0.25, (floored, plain)
