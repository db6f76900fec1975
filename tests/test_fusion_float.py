"""RTK float: what the drifting GNSS bias does to association and to the reported trees.

Issue 7's RTK-float false trees were undergrowth bushes whose scattered readings a gate about 1 m
wide (both floors' GNSS share added as independent) chained into a "stem", and a partial-arc
reading of a thick stem that the drift of its few scans put outside the stem's circle. These
tests build both on the synthetic drive (edge.fusion.synthetic.drive_by: a Gauss-Markov GNSS
bias common to every stem seen in one scan) and check that the fix removes them without
costing a real stem. The last test drives under a GNSS that drifts by metres (single point).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.drift import gm_average_factor, gm_cross_factor
from edge.fusion.synthetic import T0_NS, TrueTree, drive_by, forest, observation

TAU_S = 10.0


def test_cross_factor_is_the_double_sum_of_the_kernel():
    rng = np.random.default_rng(3)
    ta = rng.integers(0, 40_000_000_000, 60)
    tb = rng.integers(10_000_000_000, 70_000_000_000, 45)
    wa, wb = rng.uniform(0.2, 3.0, 60), rng.uniform(0.2, 3.0, 45)
    kernel = np.exp(-np.abs(ta[:, None] - tb[None, :]) / 1e9 / TAU_S)
    brute = float((wa / wa.sum()) @ kernel @ (wb / wb.sum()))
    assert gm_cross_factor(ta, wa, tb, wb, TAU_S) == pytest.approx(brute, rel=1e-12)
    assert gm_cross_factor(tb, wb, ta, wa, TAU_S) == pytest.approx(brute, rel=1e-12)
    assert gm_cross_factor(ta, wa, ta, wa, TAU_S) == pytest.approx(
        gm_average_factor(ta, TAU_S, wa), rel=1e-12
    )
    assert gm_cross_factor(ta, wa, tb, wb, math.inf) == 1.0
    # one sample against a sequence: its mean correlation with the samples
    one = gm_cross_factor(np.array([ta[0]]), np.ones(1), tb, wb, TAU_S)
    assert one == pytest.approx(float(kernel[0] @ (wb / wb.sum())), rel=1e-12)


def _fuse(drive, extra, config: FusionConfig) -> TreeMap:
    treemap = TreeMap(config)
    for k, (batch, cov) in enumerate(zip(drive.batches, drive.gnss_bias_cov_en, strict=True)):
        treemap.update(batch + extra.get(k, []), cov)
    return treemap


def _near(treemap: TreeMap, east: float, north: float, radius_m: float) -> list:
    return [t for t in treemap.trees() if math.hypot(t.east_m - east, t.north_m - north) < radius_m]


def _reading(k: int, east: float, north: float, dbh: float = 30.0):
    """An RTK-float reading: 1.5 cm random, 15 cm systematic (the GNSS bias)."""
    return observation(T0_NS + k * 200_000_000, east, north, dbh,
                       sigma_pos_random_m=0.015, sigma_pos_systematic_m=0.15)


GNSS_COV = np.eye(2) * 0.15**2


def test_readings_a_scan_apart_share_the_gnss_bias_so_30_cm_apart_they_are_two_things():
    """Two readings one scan apart carry the same GNSS bias: 30 cm between them is not drift,
    so they cannot start one track (the full gate, both floors added, takes them as one)."""
    for correlated, tracks in ((True, 2), (False, 1)):
        treemap = TreeMap(FusionConfig(correlated_gate=correlated))
        treemap.update([_reading(0, 5.0, 5.0)], GNSS_COV)
        treemap.update([_reading(1, 5.3, 5.0)], GNSS_COV)
        assert len(treemap.tracks()) == tracks


def test_a_confirmed_stem_keeps_its_readings_as_the_gnss_drifts():
    """A stem seen for 20 s while the GNSS bias walks 40 cm east stays one tree: a confirmed
    tree keeps the full, drift-proof gate."""
    treemap = TreeMap(FusionConfig())
    for k in range(100):
        treemap.update([_reading(k, 5.0 + 0.004 * k, 5.0)], GNSS_COV)
    (tree,) = treemap.trees()
    assert tree.n_obs == 100 and len(treemap.tracks()) == 1


def _bush_drive(seed: int):
    """Twelve stems along a road and a tall bush 2 m from the nearest: in 10 % of the scans
    while in view (about one a second at 5 Hz, as the simulator's bushes gave) the bush gives a
    stem-like reading somewhere on its 30 cm foliage surface (DBH 30 +- 3 cm), with the scan's
    GNSS bias like every reading of that scan."""
    rng = np.random.default_rng(seed)
    trees = [TrueTree(i + 1, 4.0 * i, 3.0 + (i % 3), rng.uniform(15.0, 50.0)) for i in range(12)]
    drive = drive_by(trees, rng, scan_hz=5.0, gnss_sigma_m=0.15, gnss_tau_s=TAU_S)
    bush = np.array([22.0, 2.0])
    extra: dict[int, list] = {}
    for k, batch in enumerate(drive.batches):
        t_s = (batch[0].t_ns - T0_NS) / 1e9
        seen = abs(bush[0] - (trees[0].east_m - 8.0 + t_s)) <= 8.0  # drive_by's view
        if seen and rng.random() < 0.1:
            ang = rng.uniform(0.0, 2.0 * np.pi)
            e, n = bush + drive.gnss_bias_en[k] + 0.3 * np.array([np.cos(ang), np.sin(ang)])
            extra[k] = [observation(batch[0].t_ns, e, n, 30.0 + rng.normal(0.0, 3.0),
                                    sigma_pos_random_m=0.015, sigma_pos_systematic_m=0.15,
                                    sigma_dbh_random_cm=2.0)]
    return trees, drive, extra, bush


def test_fewer_bushes_become_trees_and_no_stem_is_lost():
    """Over four drives the full gate chains the bush into a "stem" more often than the
    correlated one (which needs three readings that agree to the noise before a track is
    confirmed; it does not catch every bush: one whose readings happen to agree still
    confirms); every stem is found once either way."""
    phantoms = {True: 0, False: 0}
    for seed in (77, 78, 79, 80):
        trees, drive, extra, bush = _bush_drive(seed)
        for correlated in (True, False):
            treemap = _fuse(drive, extra, FusionConfig(correlated_gate=correlated))
            phantoms[correlated] += len(_near(treemap, *bush, 0.6))
            for tree in trees:
                assert len(_near(treemap, tree.east_m, tree.north_m, 0.6)) == 1
    assert phantoms[True] < phantoms[False]


@pytest.fixture(scope="module")
def arc_drive():
    """A 56 cm stem among others, and four partial-arc readings of it (DBH 20 cm, centre 20 cm
    inside the stem towards east in their own scans) in the four consecutive scans where the
    GNSS bias lies furthest east of its mean over the stem's pass; beside the stem a 12 cm one
    touching it (seen in the same scans)."""
    rng = np.random.default_rng(5)
    big = TrueTree(1, 20.0, 3.0, 56.0)
    touching = TrueTree(2, 20.0, 3.0 - 0.28 - 0.06 - 0.01, 12.0)
    others = [TrueTree(i + 3, 4.0 * i, 5.0, rng.uniform(15.0, 45.0)) for i in range(10)]
    trees = [big, touching, *others]
    drive = drive_by(trees, rng, scan_hz=5.0, gnss_sigma_m=0.15, gnss_tau_s=TAU_S)
    # the scans that see the big stem, and the GNSS bias (east) against its mean over them
    ks = [k for k, b in enumerate(drive.batches) if any(abs(o.east_m - 20.0) < 0.8 for o in b)]
    bias_e = drive.gnss_bias_en[ks, 0] - drive.gnss_bias_en[ks, 0].mean()
    window = np.convolve(bias_e, np.ones(4), mode="valid")
    start = int(np.argmax(window))
    extra: dict[int, list] = {}
    for k in ks[start:start + 4]:
        t_ns = drive.batches[k][0].t_ns
        e = big.east_m + 0.20 + drive.gnss_bias_en[k, 0]
        n = big.north_m + drive.gnss_bias_en[k, 1]
        extra[k] = [observation(t_ns, e, n, 20.0 + rng.normal(0.0, 1.0),
                                sigma_pos_random_m=0.015, sigma_pos_systematic_m=0.15)]
    return trees, drive, extra, float(bias_e[start:start + 4].mean())


def test_a_partial_arc_put_on_the_rim_by_the_drift_is_not_a_second_tree(arc_drive):
    trees, drive, extra, drift_east = arc_drive
    big, touching = trees[0], trees[1]
    assert drift_east > 0.1  # the drift of those scans puts the readings outside the stem
    old = _fuse(drive, extra, FusionConfig(shadow_overlap=False))
    assert len(_near(old, big.east_m, big.north_m, 0.5)) == 3  # big, touching and the arc
    treemap = _fuse(drive, extra, FusionConfig())
    near = _near(treemap, big.east_m, big.north_m, 0.5)
    assert len(near) == 2
    (thick,) = [t for t in near if t.dbh_cm > 40.0]
    (small,) = [t for t in near if t.dbh_cm < 40.0]
    assert abs(thick.dbh_cm - big.dbh_cm) < 2.0
    assert abs(small.dbh_cm - touching.dbh_cm) < 2.0  # the touching stem is still a tree
    assert len(treemap.trees()) == len(trees)


def test_without_drift_the_rim_rule_changes_nothing(arc_drive):
    """No GNSS-bias covariance (tau infinite): the rule needs drift to explain the offset, so
    the arc readings outside the stem stay a tree as before (the inside rule is unchanged)."""
    _, drive, extra, _ = arc_drive
    no_drift = dataclasses.replace(drive, gnss_bias_cov_en=[None] * len(drive.batches))
    with_rule = _fuse(no_drift, extra, FusionConfig())
    without = _fuse(no_drift, extra, FusionConfig(shadow_overlap=False))
    assert [t.tree_id for t in with_rule.trees()] == [t.tree_id for t in without.trees()]


@pytest.mark.parametrize("scan_hz", [2.0, 10.0])
def test_a_gnss_drifting_by_metres_gives_one_tree_per_stem(scan_hz: float):
    """Single-point GNSS under canopy: a bias of 1.2 m per axis correlated over 15 s, so a stem's
    readings move by over a metre from its track while it is in view (16 s here), by 14 cm from
    one 10 Hz scan to the next. Every stem must come out as one tree holding its readings. With
    the old 1 m search radius these eight drives gave 9-14 trees for 9 stems (extra ones in five),
    holding 52-99 % of the readings; with the tentative gate taking the bias as wholly shared
    until a tree had told the map its correlation time, at 2 Hz they gave 0-9 trees holding
    0-79 %."""
    for seed in range(4):
        rng = np.random.default_rng(seed)
        trees = forest(9, rng, spacing_m=4.0)
        drive = drive_by(trees, rng, scan_hz=scan_hz, gnss_sigma_m=1.2, gnss_tau_s=15.0)
        reported = _fuse(drive, {}, FusionConfig()).trees()
        assert len(reported) == len(trees)
        readings = sum(len(batch) for batch in drive.batches)
        assert sum(t.n_obs for t in reported) >= 0.98 * readings
        # one tree per stem, not two of one and none of another: the DBH tell them apart
        fused = np.sort([t.dbh_cm for t in reported])
        np.testing.assert_allclose(fused, np.sort([t.dbh_cm for t in trees]), atol=2.0)
