"""Honest uncertainty of the fused trees: the systematic part is a floor that many observations do
not average down. Coverage of the 95 % intervals is computed here from the truth directly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.synthetic import forest, scans
from edge.measure.types import StemObservation

CHI2_95_2DOF = 5.991464547107979


def _coverage(treemap: TreeMap, trees) -> tuple[float, float, int]:
    """(position coverage, DBH coverage, number of trees) of the 95 % intervals."""
    truth = {(round(t.east_m, 6), round(t.north_m, 6)): t for t in trees}
    t_xy = np.array([k for k in truth])
    pos_hits = dbh_hits = 0
    estimates = treemap.trees()
    for est in estimates:
        k = int(np.argmin(np.hypot(t_xy[:, 0] - est.east_m, t_xy[:, 1] - est.north_m)))
        true = truth[tuple(t_xy[k])]
        d = np.array([est.east_m - true.east_m, est.north_m - true.north_m])
        pos_hits += float(d @ np.linalg.inv(est.cov_en) @ d) <= CHI2_95_2DOF
        dbh_hits += abs(est.dbh_cm - true.dbh_cm) <= 1.96 * est.sigma_dbh_cm
    n = len(estimates)
    return pos_hits / n, dbh_hits / n, n


def _naive(batches):
    """The same observations with the systematic part declared as random noise."""
    out = []
    for batch in batches:
        out.append(
            [
                dataclasses.replace(
                    o,
                    cov_en_random=o.cov_en_random + o.cov_en_systematic,
                    cov_en_systematic=np.zeros((2, 2)),
                    sigma_dbh_random_cm=o.sigma_dbh_cm,
                    sigma_dbh_systematic_cm=0.0,
                )
                for o in batch
            ]
        )
    return out


@pytest.fixture(scope="module")
def drive():
    rng = np.random.default_rng(20261213)
    trees = forest(300, rng)
    batches = scans(trees, 30, rng, sigma_pos_random_m=0.02, sigma_pos_systematic_m=0.015)
    return trees, batches


def test_fused_95_percent_intervals_cover_about_95_percent(drive):
    trees, batches = drive
    treemap = TreeMap(FusionConfig())
    for batch in batches:
        treemap.update(batch)
    pos_cov, dbh_cov, n = _coverage(treemap, trees)
    assert n == len(trees)
    assert all(t.n_obs == len(batches) for t in treemap.trees())
    assert 0.90 <= pos_cov <= 0.98, pos_cov
    assert 0.90 <= dbh_cov <= 0.98, dbh_cov


def test_naive_fusion_that_averages_the_systematic_part_is_overconfident(drive):
    trees, batches = drive
    honest = TreeMap(FusionConfig())
    naive = TreeMap(FusionConfig())
    for batch, naive_batch in zip(batches, _naive(batches), strict=True):
        honest.update(batch)
        naive.update(naive_batch)
    pos_naive, dbh_naive, n = _coverage(naive, trees)
    assert n == len(trees)
    assert pos_naive < 0.80 and dbh_naive < 0.80, (pos_naive, dbh_naive)
    # same estimates (same weights up to the floor), only the reported sigma differs
    h = {t.tree_id: t for t in honest.trees()}
    floor_pos = 0.015
    for t in naive.trees():
        assert t.sigma_dbh_cm < h[t.tree_id].sigma_dbh_cm
        assert h[t.tree_id].sigma_east_m >= floor_pos
        assert t.sigma_east_m < floor_pos


def _rot(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def test_coverage_holds_with_anisotropic_covariances_turning_as_the_vehicle_passes():
    """Range noise along the line of sight (3 cm) and 1 cm across it, the line of sight turning
    by 120 degrees over the pass; an elongated systematic error fixed per tree."""
    rng = np.random.default_rng(99)
    trees = forest(250, rng)
    n_scans = 30
    angles = rng.uniform(0, np.pi, size=len(trees))
    rot = _rot(angles)
    sys_cov = rot @ np.diag([0.02**2, 0.008**2]) @ np.swapaxes(rot, -1, -2)
    bias = np.array([rng.multivariate_normal(np.zeros(2), c) for c in sys_cov])
    bias_dbh = rng.normal(0, 0.7, size=len(trees))
    treemap = TreeMap(FusionConfig())
    for k in range(n_scans):
        sight = angles + np.radians(-60 + 120 * k / (n_scans - 1))
        r = _rot(sight) @ np.diag([0.03**2, 0.01**2]) @ np.swapaxes(_rot(sight), -1, -2)
        batch = []
        for i, t in enumerate(trees):
            e, n = np.array([t.east_m, t.north_m]) + bias[i] + rng.multivariate_normal([0, 0], r[i])
            batch.append(
                StemObservation(
                    t_ns=1_780_000_000_000_000_000 + k * 100_000_000,
                    east_m=float(e),
                    north_m=float(n),
                    cov_en_random=r[i],
                    cov_en_systematic=sys_cov[i],
                    dbh_cm=float(t.dbh_cm + bias_dbh[i] + rng.normal(0, 1.5)),
                    sigma_dbh_random_cm=1.5,
                    sigma_dbh_systematic_cm=0.7,
                    ground_z=0.0,
                    n_points=30,
                    arc_deg=100.0,
                    range_m=4.0,
                    based_on="circle",
                )
            )
        treemap.update(batch)
    pos_cov, dbh_cov, n = _coverage(treemap, trees)
    assert n == len(trees)
    assert 0.90 <= pos_cov <= 0.98, pos_cov
    assert 0.90 <= dbh_cov <= 0.98, dbh_cov
