"""Honest uncertainty of the fused trees: the systematic part is a floor that many observations do
not average down. Coverage of the 95 % intervals is computed here from the truth directly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.synthetic import T0_NS, forest, observation, scans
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


def _outline_pass(split: bool, rng_seed: int = 7, config: FusionConfig | None = None):
    """400 stems passed at 1-12 m: each reading's DBH errs by the stem outline's harmonics k =
    2..5 (tree phases uniform, sigmas OUTLINE_CM) seen from its view direction, a common 0.3 cm
    and 1 cm of noise. ``split``: the readings say which part is the outline (else all of the
    systematic sigma is declared common, as before the outline was split off). ``config``: the
    fusion's (default: without the ovality fit, whose own test is below). Returns the fused
    trees' (distance from the path m, DBH error cm, sigma cm)."""
    rng = np.random.default_rng(rng_seed)
    outline_cm = np.array([1.0, 0.4, 0.3, 0.2])
    k = np.arange(2, 6)
    n_trees, common_cm, noise_cm, true_dbh = 400, 0.3, 1.0, 30.0
    dist = rng.uniform(1.0, 12.0, n_trees)
    phases = rng.uniform(0.0, 2 * np.pi, (n_trees, 4))
    bias = rng.normal(0.0, common_cm, n_trees)
    sigma_sys = float(np.hypot(common_cm, np.linalg.norm(outline_cm)))
    treemap = TreeMap(config or FusionConfig(ovality_fit=False))
    for step, along in enumerate(np.linspace(-15.0, 15.0, 31)):
        batch = []
        for i in range(n_trees):
            if np.hypot(along, dist[i]) > 15.0:
                continue
            view = float(np.arctan2(-along, dist[i]))  # azimuth, vehicle to stem (E, N)
            err = (np.sqrt(2) * outline_cm * np.cos(k * (view - phases[i]))).sum()
            batch.append(observation(
                T0_NS + step * 500_000_000, 50.0 * i + rng.normal(0, 0.01), dist[i],
                true_dbh + err + bias[i] + rng.normal(0.0, noise_cm),
                sigma_pos_random_m=0.01, sigma_dbh_random_cm=noise_cm,
                sigma_dbh_systematic_cm=sigma_sys, view_azimuth_rad=view,
                sigma_dbh_outline_cm=tuple(outline_cm) if split else ()))
        treemap.update(batch)
    rows = [(dist[round(t.east_m / 50.0)], t.dbh_cm - true_dbh, t.sigma_dbh_cm)
            for t in treemap.trees()]
    assert len(rows) == n_trees
    return np.array(rows)


def test_the_outline_share_of_the_dbh_floor_averages_over_the_view_directions():
    """A stem's outline errs from each side by its own amount: readings from around it average
    that out (a stem 1 m from the path is seen over 170 degrees, 12 m over 100). Taken as common
    to every reading, the near stems' intervals are far too wide; split off, they cover about
    95 % at every distance."""
    split, common = _outline_pass(True), _outline_pass(False)
    assert np.array_equal(split[:, 1], common[:, 1])  # the same estimates, other sigmas
    for rows, lo, hi in ((split, 0.93, 0.97), (common, 0.99, 1.0)):
        near = rows[rows[:, 0] < 5.0]
        cover = np.mean(np.abs(near[:, 1]) <= 1.96 * near[:, 2])
        assert lo <= cover <= hi, cover
    z = split[:, 1] / split[:, 2]
    assert 0.93 <= np.mean(np.abs(z) <= 1.96) <= 0.97
    for lo_m, hi_m in ((1, 5), (5, 9), (9, 12)):
        part = z[(split[:, 0] >= lo_m) & (split[:, 0] < hi_m)]
        assert 0.85 <= np.sqrt(np.mean(part**2)) <= 1.15, (lo_m, np.sqrt(np.mean(part**2)))


def test_the_ovality_fit_takes_the_seen_sides_ovality_off_and_keeps_the_coverage():
    """The same 400 stems with the ovality fitted from the view directions (edge.fusion.ovality,
    the default): the DBH errs less (rms 0.60 -> 0.50 cm; within 5 m of the path, where the
    views span the widest, 0.68 -> 0.45), and the intervals still cover about 95 %. They are
    nowhere too narrow; within 5 m they are wider than the error (z rms 0.83): the scatter
    floor's heterogeneity (a noisy estimate, truncated at zero) now binds more often there."""
    fitted, mean = _outline_pass(True, config=FusionConfig()), _outline_pass(True)
    for rows in (fitted, mean):
        rows[:, 0] = rows[:, 0] < 5.0  # near the path
    rms = {name: [np.sqrt(np.mean(rows[rows[:, 0] == near, 1] ** 2)) for near in (0, 1)]
           for name, rows in (("fit", fitted), ("mean", mean))}
    assert rms["fit"][1] < 0.75 * rms["mean"][1], rms
    assert rms["fit"][0] < rms["mean"][0], rms
    z = fitted[:, 1] / fitted[:, 2]
    assert 0.93 <= np.mean(np.abs(z) <= 1.96) <= 0.97
    for near in (0, 1):
        z_rms = np.sqrt(np.mean(z[fitted[:, 0] == near] ** 2))
        assert 0.75 <= z_rms <= 1.1, (near, z_rms)


def test_the_outline_scatter_is_what_the_view_directions_do_not_share():
    """FloorSums.outline_scatter_cm2: nothing for readings from one direction, the whole outline
    variance (1 + 0.25 cm^2) for readings spread evenly around the stem."""
    from edge.fusion.floor import FloorSums
    from edge.fusion.observation import filter_noise, systematic_covariance
    from edge.fusion.synthetic import observation

    scatter = {}
    for name, views in (("one side", np.zeros(8)), ("around", np.arange(8) * np.pi / 4)):
        sums = FloorSums()
        for v in views:
            o = observation(T0_NS, 0.0, 0.0, 30.0, sigma_dbh_systematic_cm=1.2,
                            view_azimuth_rad=float(v), sigma_dbh_outline_cm=(1.0, 0.5))
            sums.add(o, filter_noise(o), systematic_covariance(o))
        scatter[name] = sums.outline_scatter_cm2()
    assert scatter["one side"] < 1e-12
    assert abs(scatter["around"] - 1.25) < 1e-9


def test_readings_that_disagree_beyond_their_sigmas_widen_the_dbh_floor(drive):
    """An error the observations do not declare, 1.5 cm common to a tree's readings and 1.5 cm
    more from reading to reading (foliage read as bark, say): the readings' scatter widens the
    tree's DBH floor (``scatter_floor``) to cover 0.91 of the trees, where the declared floor
    alone covers 0.49. The scatter is a lower bound: a common part larger than it stays
    uncovered (2 cm over 1.5 cm of scatter: 0.82)."""
    trees, batches = drive
    rng = np.random.default_rng(3)
    common = rng.normal(0.0, 1.5, len(trees))
    hidden = [[dataclasses.replace(o, dbh_cm=o.dbh_cm + common[i] + rng.normal(0.0, 1.5))
               for i, o in enumerate(batch)] for batch in batches]
    covered = {}
    for floor in (True, False):
        treemap = TreeMap(FusionConfig(scatter_floor=floor))
        for batch in hidden:
            treemap.update(batch)
        _, covered[floor], n = _coverage(treemap, trees)
        assert n == len(trees)
    assert 0.88 <= covered[True] <= 0.99, covered
    assert covered[False] < 0.6, covered
