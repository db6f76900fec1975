"""measure_stem end to end on ray-cast synthetic stems (tests/measure_synth.py): the observation's
fields, its budget adding up, the linear propagation checked by Monte Carlo, bad input."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.fusion.observation import filter_noise
from edge.measure import uncertainty as unc
from edge.measure.errors import MeasureError
from edge.measure.stem import MeasureConfig, measure_stem
from edge.measure.types import StemObservation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_synth import Defects, synth_stem

CLEAN = Defects(clutter_prob=0.0, ground_known_prob=1.0)


#: no pose or extrinsic error: what a stem's own geometry does to its reading
EXACT = dataclasses.replace(CLEAN, pose_bias_sigma_m=0.0, pose_noise_sigma_m=0.0,
                            heading_sigma_rad=0.0, extrinsic_xyz_m=(0.0, 0.0, 0.0),
                            extrinsic_rpy_rad=(0.0, 0.0, 0.0))


def _leaned(points, rng: np.random.Generator, tilt: float = 0.25):
    """(points, lean (2,)): the synthetic vertical stem's points sheared along a lean of
    ``tilt`` (dx/dz) in a random direction about breast height, the finder's lean set to it."""
    a = rng.uniform(0, 2 * np.pi)
    lean = tilt * np.array([np.cos(a), np.sin(a)])
    xyz = points.xyz.copy()
    xyz[:, :2] += (xyz[:, 2] - (points.ground_z + 1.3))[:, None] * lean
    return dataclasses.replace(points, xyz=xyz, lean=(lean[0], lean[1])), lean


def observe(seed: int, kind: str = "circle", defects: Defects = CLEAN, **kw):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        points, truth = synth_stem(rng, kind, defects, **kw)
        obs = measure_stem(points)
        if isinstance(obs, StemObservation):
            return points, truth, obs
    raise AssertionError("no observation in 50 tries")


def test_observation_fields_and_budget_add_up():
    points, truth, obs = observe(4)
    assert set(obs.budget) == set(unc.STAGES) == set(obs.position_budget)
    total = np.sqrt(sum(v**2 for v in obs.budget.values()))
    assert total == pytest.approx(obs.sigma_dbh_cm, rel=1e-9)
    assert obs.sigma_dbh_cm == pytest.approx(
        np.hypot(obs.sigma_dbh_random_cm, obs.sigma_dbh_systematic_cm))
    pos_total = np.sqrt(sum(v**2 for v in obs.position_budget.values()))
    assert pos_total == pytest.approx(np.sqrt(np.trace(obs.cov_en) / 2), rel=1e-9)
    for cov in (obs.cov_en_random, obs.cov_en_systematic):
        assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) >= -1e-15)
    assert obs.budget["correction"] == 0.0 and obs.budget["segmentation"] == 0.0
    assert obs.position_budget["pose"] > 0.09  # the 0.10 m RTK-float bias is in it
    assert np.all(np.isfinite(np.linalg.eigvalsh(obs.cov_en_systematic)))
    assert set(obs.based_on.split("+")) <= {"circle", "extreme", "slices"}
    assert all(isinstance(v, float) for v in obs.features.values())
    assert obs.t_ns == points.t_ns and obs.source == "lidar"
    assert abs(obs.dbh_cm - truth.dbh_cm) < 4 * obs.sigma_dbh_cm
    assert 0 < obs.arc_deg <= 360 and obs.n_points == len(points.xyz)


def test_candidates_are_weighted_for_the_tree_and_one_scan_gives_the_single_reading_weights():
    """reconcile_scans = 1 weighs the used candidates by their own variances (the single
    reading's inverse-variance weights); the default weighs them as a tree's fusion of many
    readings sees them, which moves the value but keeps it between the candidates and keeps the
    budget that of the combination."""
    moved = 0
    for seed in range(6):
        points, _, _ = observe(seed)
        one = measure_stem(points, MeasureConfig(reconcile_scans=1))
        tree = measure_stem(points, MeasureConfig())
        used = one.based_on.split("+")
        vals = np.array([one.features[f"{n}_dbh_cm"] for n in used])
        w = 1 / np.array([one.features[f"{n}_sigma_cm"] for n in used]) ** 2
        assert one.dbh_cm == pytest.approx(w @ vals / w.sum(), rel=1e-9)
        assert tree.based_on == one.based_on
        assert vals.min() - 1e-9 <= tree.dbh_cm <= vals.max() + 1e-9
        total = np.sqrt(sum(v**2 for v in tree.budget.values()))
        assert total == pytest.approx(tree.sigma_dbh_cm, rel=1e-9)
        moved += len(used) > 1 and abs(tree.dbh_cm - one.dbh_cm) > 1e-3
    assert moved >= 3


def test_nan_rows_cost_only_themselves():
    points, _, obs = observe(6)
    xyz = points.xyz.copy()
    xyz[::17] = np.nan
    bad = dataclasses.replace(points, xyz=np.vstack([points.xyz, xyz[::17]]),
                              sensor_xyz=np.vstack([points.sensor_xyz, points.sensor_xyz[::17]]))
    again = measure_stem(bad)
    assert isinstance(again, StemObservation)
    assert again.dbh_cm == pytest.approx(obs.dbh_cm)
    assert again.east_m == pytest.approx(obs.east_m)


def test_malformed_arrays_raise_a_typed_error():
    points, _, _ = observe(6)
    with pytest.raises(MeasureError):
        measure_stem(dataclasses.replace(points, xyz=points.xyz[:, :2]))
    with pytest.raises(MeasureError):
        measure_stem(dataclasses.replace(points, sensor_xyz=points.sensor_xyz[:3]))


def test_segmentation_and_correction_enter_the_budget():
    points, _, obs = observe(8)
    seg = measure_stem(dataclasses.replace(points, seg_uncertainty=0.2, source="camera"))
    assert seg.budget["segmentation"] == pytest.approx(0.5 * 0.2 * seg.dbh_cm)
    assert seg.sigma_dbh_random_cm > obs.sigma_dbh_random_cm
    assert seg.source == "camera"

    class PlusOne:
        def correct(self, dbh_cm, features):
            assert "arc_deg" in features and "range_m" in features
            return dbh_cm + 1.0, 0.5

    corr = measure_stem(points, MeasureConfig(), corrector=PlusOne())
    assert corr.dbh_cm == pytest.approx(obs.dbh_cm + 1.0)
    assert corr.budget["correction"] == pytest.approx(0.5)
    assert corr.features["uncorrected_dbh_cm"] == pytest.approx(obs.dbh_cm)


def test_paper_rule_is_an_option():
    points, _, _ = observe(10)
    obs = measure_stem(points, MeasureConfig(reconcile_rule="paper"))
    assert isinstance(obs, StemObservation)


def test_linear_propagation_matches_monte_carlo_spread_of_the_noise_part():
    """Same stem, same view; only the LiDAR noise, azimuth phase and mixed pixels vary: the
    spread of the DBH and of the position must match the propagated random part."""
    noise_only = Defects(clutter_prob=0.0, ground_known_prob=1.0, pose_bias_sigma_m=0.0,
                         pose_noise_sigma_m=0.0, heading_sigma_rad=0.0,
                         extrinsic_xyz_m=(0, 0, 0), extrinsic_rpy_rad=(0, 0, 0))
    for geometry_seed, range_m in ((1, 3.0), (2, 7.0)):
        dbh, pos, sig_d, cov_p = [], [], [], []
        rng = np.random.default_rng(100 + geometry_seed)
        for _ in range(60):
            points, _ = synth_stem(rng, "circle", noise_only,
                                       geometry_rng=np.random.default_rng(geometry_seed),
                                       range_m=range_m)
            obs = measure_stem(points)
            if not isinstance(obs, StemObservation):
                continue
            dbh.append(obs.dbh_cm)
            pos.append([obs.east_m, obs.north_m])
            sig_d.append(obs.sigma_dbh_random_cm)
            cov_p.append(obs.cov_en_random)
        assert len(dbh) > 40
        mc = np.std(dbh)
        lin = np.sqrt(np.mean(np.square(sig_d)))
        # the propagated noise part may be conservative (it books the fit's errors-in-variables
        # bias as uncertainty) but never optimistic beyond sampling error
        assert 0.8 < lin / mc < 2.0, (lin, mc)
        mc_p = np.sqrt(np.trace(np.cov(np.array(pos).T)) / 2)
        lin_p = np.sqrt(np.mean([np.trace(c) / 2 for c in cov_p]))
        assert 0.8 < lin_p / mc_p < 2.0, (lin_p, mc_p)


def test_shape_tables_are_what_the_geometry_gives():
    cc, cx, xx = unc.shape_moment_tables(arcs_deg=np.array([120.0, 180.0]), n_dirs=12)
    rows = [2, 4]
    assert np.allclose(cc, unc.SHAPE_CC[rows], rtol=0.1, atol=0.02)
    assert np.allclose(cx, unc.SHAPE_CX[rows], rtol=0.1, atol=0.02)
    assert np.allclose(xx, np.tile(unc.SHAPE_XX, (2, 1)), rtol=0.1, atol=0.02)


def test_rings_and_silhouettes_are_per_sweep():
    """A window of five sweeps taken over 0.5 m of drive: with StemPoints.sweep the extreme-points
    DBH is that of one sweep (within noise); taken as one sweep, each ring is the union of five
    silhouettes with interleaved azimuths (a fifth of the step), so it looks wider."""
    quiet = Defects(clutter_prob=0.0, ground_known_prob=1.0, pose_bias_sigma_m=0.0,
                    pose_noise_sigma_m=0.0, heading_sigma_rad=0.0, extrinsic_xyz_m=(0, 0, 0),
                    extrinsic_rpy_rad=(0, 0, 0))
    err_sweep, err_merged = [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        views = [synth_stem(rng, "circle", quiet, geometry_rng=np.random.default_rng(50 + seed),
                            range_m=6.0, lateral_m=lat) for lat in np.linspace(0, 0.5, 5)]
        truth = views[0][1]
        xyz = np.vstack([v[0].xyz for v in views])
        sensor = np.vstack([v[0].sensor_xyz for v in views])
        sweep = np.concatenate([np.full(len(v[0].xyz), i) for i, v in enumerate(views)])
        both = dataclasses.replace(views[0][0], xyz=xyz, sensor_xyz=sensor, sweep=sweep)
        obs = measure_stem(both)
        merged = measure_stem(dataclasses.replace(both, sweep=None))
        if isinstance(obs, StemObservation) and isinstance(merged, StemObservation):
            err_sweep.append(obs.features["extreme_dbh_cm"] - truth.dbh_cm)
            err_merged.append(merged.features["extreme_dbh_cm"] - truth.dbh_cm)
    assert len(err_sweep) >= 8
    assert abs(np.nanmean(err_sweep)) < 1.0, err_sweep
    assert np.nanmean(err_merged) > np.nanmean(err_sweep) + 0.5, (err_merged, err_sweep)
    with pytest.raises(MeasureError):
        measure_stem(dataclasses.replace(both, sweep=sweep[:-1]))


def test_candidate_disagreement_is_booked_where_its_parts_belong():
    """The PDG scale factor (chi2 / dof > 1) inflates the whole combination w^T (C_noise +
    C_shape) w: its noise share goes to the random part (another scan is another draw, fusion
    averages it), its shape share to the systematic part; the total is what S^2 gives."""
    found = 0
    rng = np.random.default_rng(77)
    for _ in range(200):
        points, _ = synth_stem(rng, "ellipse", Defects())
        obs = measure_stem(points)
        if not isinstance(obs, StemObservation):
            continue
        dof = len(obs.based_on.split("+")) - 1
        if dof < 1 or obs.features["chi2"] <= 1.5 * dof:
            continue
        plain = measure_stem(points, MeasureConfig(scale_by_disagreement=False))
        d_rand = obs.sigma_dbh_random_cm**2 - plain.sigma_dbh_random_cm**2
        d_sys = obs.sigma_dbh_systematic_cm**2 - plain.sigma_dbh_systematic_cm**2
        assert d_rand > 0 and d_sys >= 0, (d_rand, d_sys)
        # the same observation otherwise: the inflation touches only "fit" and "shape"
        assert obs.dbh_cm == plain.dbh_cm
        for stage in ("lidar", "extrinsic", "pose", "segmentation", "correction"):
            assert obs.budget[stage] == pytest.approx(plain.budget[stage], rel=1e-12)
        found += 1
        if found == 3:
            break
    assert found == 3, "no candidate set that disagrees beyond its sigmas"


def _fused_far_stem() -> tuple[float, float]:
    """Twenty readings of one stem (34 cm) 12 m away from about one place (the sensor moved 5 cm
    a reading; only the noise, azimuth phase and mixed pixels redrawn), fused: the tree's
    systematic DBH floor (the part more readings do not shrink) and the readings' footprint
    term, cm, averaged with the filter's weights."""
    from edge.fusion.observation import filter_noise
    from edge.fusion.treemap import TreeMap

    rng = np.random.default_rng(5)
    tree_map, footprint, weights = TreeMap(), [], []
    for k in range(20):
        points, _ = synth_stem(rng, "circle", CLEAN, geometry_rng=np.random.default_rng(19),
                               range_m=12.0, lateral_m=0.05 * k)
        obs = measure_stem(dataclasses.replace(points, t_ns=points.t_ns + k * 500_000_000))
        if isinstance(obs, StemObservation):
            tree_map.update([obs])
            footprint.append(obs.budget["footprint"])
            weights.append(1.0 / filter_noise(obs)[2, 2])
    (track,) = tree_map.reported()
    assert track.n_obs == len(footprint) >= 15
    return float(np.sqrt(track.floor()[2, 2])), float(np.average(footprint, weights=weights))


def test_the_footprint_widening_common_to_a_stems_readings_is_not_averaged_away(monkeypatch):
    """The beam footprint widens a far stem's silhouette alike in every reading from about one
    range: its common share is systematic, in the fused DBH's floor that more readings do not
    shrink; booked all random (FOOTPRINT_COMMON = 0), twenty readings average it away. The
    filter weighs the readings alike both ways (its noise holds the footprint either way), so
    the floor's common part, the weighted mean of sqrt(rest^2 + footprint^2), exceeds the one
    without by at least the mean footprint in quadrature (Minkowski)."""
    floor, footprint = _fused_far_stem()
    assert footprint > 0.5  # cm at 12 m: w = (12.7 mm + 3 mrad x 12 m) / 2 on each side
    monkeypatch.setattr(unc, "FOOTPRINT_COMMON", 0.0)
    floor_random, footprint_random = _fused_far_stem()
    assert footprint_random == 0.0
    assert floor**2 - floor_random**2 >= footprint**2 * (1 - 1e-9), (floor, floor_random,
                                                                    footprint)


def test_a_leaning_stem_is_fitted_about_the_finders_lean():
    """Stems leaning 14 degrees (the synthetic vertical stem's points sheared along the lean
    about breast height, no pose or extrinsic error): with the stem finder's lean as the centre
    of the lean prior the fit takes the lean and the breast-height centre is nearly as good as
    the vertical stem's (the median error 1.20x over these 150 stems: the lean's two parameters
    cost the centre some precision); with the vertical prior (sigma 0.1) the fitted lean stays
    near zero."""
    rng = np.random.default_rng(21)
    lean_err, pos_err = [], []
    for _ in range(150):
        points, truth = synth_stem(rng, "circle", EXACT)
        leaning, lean = _leaned(points, rng)
        obs = [measure_stem(p) for p in (points, leaning,
                                         dataclasses.replace(leaning, lean=(0.0, 0.0)))]
        if all(isinstance(o, StemObservation) for o in obs):
            lean_err.append([np.hypot(o.features["lean_east"] - lean[0],
                                      o.features["lean_north"] - lean[1]) for o in obs[1:]])
            pos_err.append([np.hypot(o.east_m - truth.centre_en[0], o.north_m - truth.centre_en[1])
                            for o in obs])
    lean_err, pos_err = np.array(lean_err), np.array(pos_err)
    assert len(lean_err) >= 110
    assert np.median(lean_err[:, 0]) < 0.03 and np.median(lean_err[:, 1]) > 0.2
    assert np.median(pos_err[:, 1]) <= 1.3 * np.median(pos_err[:, 0])


def test_the_footprint_widening_setting_moves_the_silhouette_by_its_share_of_the_footprint():
    """footprint_widening is the share of the footprint's half-width w (at the stem's range)
    taken off each silhouette edge: from 0.5 to 0.75 the extreme-points DBH falls by a quarter
    of w per edge, 2 x w / 4, and the reconciled DBH falls with it (on the median: the
    chi-square gate may keep another set of candidates)."""
    rng = np.random.default_rng(31)
    ratios, falls = [], []
    for _ in range(40):
        points, _truth = synth_stem(rng, "circle", CLEAN, range_m=float(rng.uniform(6, 12)))
        a, b = (measure_stem(points, MeasureConfig(footprint_widening=f)) for f in (0.5, 0.75))
        if not (isinstance(a, StemObservation) and isinstance(b, StemObservation)):
            continue
        if np.isfinite(a.features["extreme_dbh_cm"]) and np.isfinite(b.features["extreme_dbh_cm"]):
            cfg = MeasureConfig()
            w = 0.5 * (cfg.beam_exit_width_m + cfg.beam_divergence_rad * a.range_m)
            ratios.append((a.features["extreme_dbh_cm"] - b.features["extreme_dbh_cm"])
                          / (100 * 2 * 0.25 * w))
        falls.append(a.dbh_cm - b.dbh_cm)
    assert len(ratios) >= 25
    assert 0.9 < np.median(ratios) < 1.2
    assert np.median(falls) > 0.2


def test_a_stem_split_out_of_foliage_books_the_clutter_stage():
    """The same points marked cluttered (the finder split them out of foliage): the same DBH
    and centre, the clutter stage clutter_dbh_rel x DBH added to the systematic DBH sigma and
    its view-aligned share to the systematic position; the fusion's filter weighs the reading
    down by it. Unmarked readings book none."""
    points, _truth, obs = observe(4)
    marked = measure_stem(dataclasses.replace(points, cluttered=True))
    assert obs.budget["clutter"] == 0.0 and obs.position_budget["clutter"] == 0.0
    assert marked.dbh_cm == obs.dbh_cm and (marked.east_m, marked.north_m) == (obs.east_m,
                                                                               obs.north_m)
    s = MeasureConfig().clutter_dbh_rel * obs.dbh_cm
    assert marked.budget["clutter"] == pytest.approx(s)
    assert marked.sigma_dbh_systematic_cm**2 == pytest.approx(obs.sigma_dbh_systematic_cm**2
                                                              + s**2)
    added = marked.cov_en_systematic - obs.cov_en_systematic
    view = np.array([obs.east_m, obs.north_m]) - points.sensor_xyz.mean(axis=0)[:2]
    view /= np.linalg.norm(view)
    assert view @ added @ view == pytest.approx((s / 200) ** 2, rel=0.02)
    across = np.array([-view[1], view[0]])
    assert across @ added @ across == pytest.approx((s / 400) ** 2, rel=0.05)
    assert np.allclose(marked.cov_en_random, obs.cov_en_random)
    assert marked.sigma_dbh_random_cm == obs.sigma_dbh_random_cm
    noise, noise_marked = filter_noise(obs), filter_noise(marked)
    assert noise_marked[2, 2] == pytest.approx(noise[2, 2] + s**2)
    assert np.all(np.diag(noise_marked)[:2] > np.diag(noise)[:2])


def test_the_ground_maps_error_moves_a_leaning_stems_centre_along_its_lean():
    """The ground a stem's breast height is measured from (the ground map's, StemPoints.ground_z)
    errs by ground_sigma_m (0.15 m) out to 10 m, more from further (edge.measure.uncertainty,
    ground). Measured again with that ground 0.3 m higher and lower, a stem leaning 0.25 (14
    deg) has its centre moved by 0.25 x 0.3 m along the lean; the budget books that lean times
    the sigma, systematic; a vertical stem books almost nothing of it in its position."""
    cfg = MeasureConfig()
    rng = np.random.default_rng(8)
    moved, booked, vertical = [], [], []
    for _ in range(40):
        points, _ = synth_stem(rng, "circle", EXACT)
        leaning, lean = _leaned(points, rng)
        obs = [measure_stem(dataclasses.replace(leaning, ground_z=points.ground_z + dz))
               for dz in (-0.3, 0.0, 0.3)]
        upright = measure_stem(points)
        if not all(isinstance(o, StemObservation) for o in (*obs, upright)):
            continue
        shift = np.array([obs[2].east_m - obs[0].east_m, obs[2].north_m - obs[0].north_m]) / 0.6
        moved.append(shift - lean)
        sigma = unc.ground_map_sigma_m(obs[1].range_m, cfg.ground_sigma_m,
                                       cfg.ground_sigma_onset_m, cfg.ground_sigma_efold_m)
        assert sigma >= cfg.ground_sigma_m
        # per-axis rms of the rank-one l l^T sigma^2, all of it in the systematic part
        fitted = np.array([obs[1].features["lean_east"], obs[1].features["lean_north"]])
        booked.append(obs[1].position_budget["ground"] / (np.linalg.norm(fitted) * sigma
                                                          / np.sqrt(2)))
        assert obs[1].budget["ground"] == pytest.approx(cfg.taper_cm_per_m * sigma)
        vertical.append(upright.position_budget["ground"] / sigma)
    assert len(moved) >= 30
    # the centre follows the lean, to a fifth of it (measured 0.027 of 0.25: bands 0.6 m
    # apart hold other points); the old ground (no term) would have booked none of it
    assert np.median(np.linalg.norm(moved, axis=1)) < 0.05
    np.testing.assert_allclose(booked, 1.0, rtol=1e-9)
    assert np.median(vertical) < 0.03  # a fitted lean of a few hundredths
