"""The heading check (edge.fusion.heading_check): a heading bias read back from the trees'
readings, on synthetic drive-bys and through a whole replay of a simulated drive."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edge.fusion.config import FusionConfig
from edge.fusion.heading_check import (
    SIGMA_FLOOR_DEG,
    HeadingEstimate,
    HeadingSums,
    estimate_heading,
    heading_of,
    heading_report,
)
from edge.fusion.store import TreeStore
from edge.fusion.synthetic import T0_NS, observation
from edge.fusion.treemap import TreeMap
from edge.outputs.evaluate import Evaluation, evaluate, read_truth
from edge.pipeline.config import EdgeConfig
from edge.pipeline.run import rig_of, run_replay
from edge.sim.run import SimConfig, simulate

NS = 1_000_000_000
SPEED_MPS = 1.0


def _drive_by(heading_bias_deg: float, rng: np.random.Generator, *, trees: int = 12,
              sigma_m: float = 0.02, common_m: float = 0.0, first_tree: int = 0,
              drift_m: float = 0.0) -> list[list[tuple]]:
    """Trees 3-9 m left and right of a lane along +E, each read every 0.5 s while it is within
    10 m: per tree, its (reading, antenna (E, N) m) in time order. Every reading is turned by
    the heading bias about the antenna (on the lane, at E = v t) and given noise; ``common_m``:
    a position error common to a tree's readings (a GNSS bias, a stem shape), which the check
    must not take for a turn; ``drift_m``: a GNSS bias drifting with time (Gauss-Markov, 10 s),
    shared by the readings of one time."""
    yaw = -math.radians(heading_bias_deg)  # the yaw error of a heading read too high
    turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    drift = np.zeros((160, 2))  # one per reading time
    if drift_m:
        phi = math.exp(-0.5 / 10.0)
        drift[0] = rng.normal(0.0, drift_m, 2)
        for i in range(1, len(drift)):
            drift[i] = phi * drift[i - 1] + math.sqrt(1 - phi**2) * rng.normal(0.0, drift_m, 2)
    out = []
    for k in range(first_tree, first_tree + trees):
        tree = np.array([4.0 + 5.0 * k, (3.0 + 0.5 * k) * (-1) ** k])
        offset = rng.normal(0.0, common_m, 2)
        readings = []
        for i, t in enumerate(np.arange(0.0, 80.0, 0.5)):
            antenna = np.array([SPEED_MPS * t, 0.0])
            if np.hypot(*(tree - antenna)) > 10.0:
                continue
            seen = (antenna + turn @ (tree - antenna) + offset + drift[i]
                    + rng.normal(0.0, sigma_m, 2))
            readings.append((observation(T0_NS + int(t * NS), seen[0], seen[1], 30.0,
                                         sigma_pos_random_m=sigma_m), antenna))
        out.append(readings)
    return out


def _sums(readings: list[tuple]) -> HeadingSums:
    sums = HeadingSums.first(*readings[0])
    for obs, antenna in readings[1:]:
        sums.add(obs, antenna)
    return sums


@pytest.mark.parametrize("bias_deg", [0.0, 0.6, -1.5])
def test_the_check_reads_back_the_heading_bias_that_turned_the_readings(bias_deg) -> None:
    trees = _drive_by(bias_deg, np.random.default_rng(7), common_m=0.05)
    est = estimate_heading([_sums(r) for r in trees])
    assert est is not None and est.trees == 12
    assert abs(est.bias_deg - bias_deg) < 3 * est.sigma_deg
    assert SIGMA_FLOOR_DEG <= est.sigma_deg < 0.05  # 12 trees, 2 cm readings


def test_a_tree_split_into_two_tracks_and_merged_counts_as_one() -> None:
    trees = _drive_by(0.8, np.random.default_rng(3))
    whole = [_sums(r) for r in trees]
    split = []
    for r in trees:
        first, second = _sums(r[:10]), _sums(r[10:])
        first.merge(second)
        split.append(first)
    a, b = estimate_heading(whole), estimate_heading(split)
    assert a is not None and b is not None
    assert b.observations == a.observations and b.trees == a.trees
    assert b.bias_deg == pytest.approx(a.bias_deg, abs=1e-9)
    assert split[0].mean_turn() == pytest.approx(whole[0].mean_turn(), abs=1e-9)


def test_a_tree_that_disagrees_with_the_others_is_left_out() -> None:
    trees = [_sums(r) for r in _drive_by(0.5, np.random.default_rng(5))]
    # a bush read as a stem: its readings swing across the line of sight as a 10 deg turn would
    bush = _sums(_drive_by(10.0, np.random.default_rng(6), trees=1)[0])
    est = estimate_heading([*trees, bush])
    assert est is not None and est.trees == 12
    assert abs(est.bias_deg - 0.5) < 3 * est.sigma_deg


def test_with_too_few_trees_there_is_no_estimate_and_the_report_says_why() -> None:
    assert estimate_heading([_sums(r) for r in _drive_by(1.0, np.random.default_rng(1),
                                                          trees=2)]) is None
    report = heading_report(None, 0.2, 0.0, False)
    assert report["heading_bias_deg"] is None and "too few trees" in str(report["reason"])


def _scans(trees: list[list[tuple]]) -> list[list[tuple]]:
    """The readings regrouped into scans (one per reading time), each (reading, antenna)."""
    scans: dict[int, list[tuple]] = {}
    for readings in trees:
        for obs, antenna in readings:
            scans.setdefault(obs.t_ns, []).append((obs, antenna))
    return [scans[t] for t in sorted(scans)]


def _feed(tree_map: TreeMap, scans: list[list[tuple]]) -> TreeMap:
    for scan in scans:
        tree_map.update([o for o, _ in scan], None, scan[0][1])
    return tree_map


def _errors(tree_map: TreeMap, true: list[np.ndarray]) -> np.ndarray:
    """Each reported tree's distance (m) to the nearest true stem."""
    return np.array([min(np.hypot(t.east_m - p[0], t.north_m - p[1]) for p in true)
                     for t in tree_map.trees()])


TRUE = [np.array([4.0 + 5.0 * k, (3.0 + 0.5 * k) * (-1) ** k]) for k in range(12)]


def test_the_map_takes_a_bias_its_heading_sigma_does_not_cover_off_its_trees(tmp_path) -> None:
    scans = _scans(_drive_by(0.8, np.random.default_rng(11)))
    biased = _feed(TreeMap(), scans)
    est = heading_of(biased.reported())
    assert est is not None and abs(est.bias_deg - 0.8) < 3 * est.sigma_deg
    assert biased.heading_correction() == est  # 0.8 deg: beyond 3 sigma and 1.96 x 0.2 deg
    left = _feed(TreeMap(FusionConfig(heading_correction=False)), scans)
    assert len(biased.trees()) == len(left.trees()) == 12
    assert np.sqrt(np.mean(_errors(left, TRUE) ** 2)) > 0.08  # 0.8 deg at 3-10 m
    assert np.sqrt(np.mean(_errors(biased, TRUE) ** 2)) < 0.02
    # the readings fused corrected, and the trees moved to the correction (Track.realign),
    # split no tree: the map left as read keeps some of their readings in tentative tracks
    assert len(biased.tracks()) == 12 < len(left.tracks())
    # within what the stated sigma covers, the trees are put back as read (what the readings'
    # corrections took off): where they hold the same readings, where the map left as read has
    # them
    biased.heading_sigma_deg = 0.5
    assert biased.heading_correction() is None
    same = [(a, b) for a, b in zip(biased.trees(), left.trees(), strict=True) if a.n_obs == b.n_obs]
    assert len(same) >= 9
    np.testing.assert_allclose([(a.east_m, a.north_m) for a, _ in same],
                               [(b.east_m, b.north_m) for _, b in same], rtol=0, atol=1e-9)


def test_a_large_bias_is_taken_off_the_readings_before_they_are_associated(tmp_path) -> None:
    scans = _scans(_drive_by(-2.0, np.random.default_rng(12)))
    on = _feed(TreeMap(), scans)
    off = _feed(TreeMap(FusionConfig(heading_correction=False)), scans)
    # read back from the first ten trees and then taken off the readings, the trees split
    # before that moved to it and merged (Track.realign): one tree for each stem, where the
    # map left as read splits some by readings that swing across the line of sight; every
    # reported one where it stands
    assert math.degrees(-on.heading_applied) == pytest.approx(-2.0, abs=0.1)
    assert off.heading_applied == 0.0
    assert len(on.tracks()) == len(on.trees()) == len(TRUE) < len(off.trees())
    assert np.sqrt(np.mean(_errors(on, TRUE) ** 2)) < 0.02
    # a map stored halfway goes on as the uninterrupted one: its readings' sums and the
    # correction it applies are stored with it
    half = len(scans) // 2
    first = _feed(TreeMap(), scans[:half])
    with TreeStore(tmp_path / "map.sqlite") as store:
        store.save_all(first)
        restored = store.load()
    assert restored.heading_applied == first.heading_applied != 0.0
    _feed(restored, scans[half:])
    assert [(t.east_m, t.north_m, t.cov_en.tolist()) for t in restored.trees()] == [
        (t.east_m, t.north_m, t.cov_en.tolist()) for t in on.trees()]


def test_only_a_bias_beyond_three_sigma_and_twice_the_stated_sigma_is_significant(caplog) -> None:
    assert not heading_report(HeadingEstimate(0.35, 0.02, 10, 400), 0.2, 0.0,
                              False)["significant"]
    assert not heading_report(HeadingEstimate(0.5, 0.2, 10, 400), 0.2, 0.0, False)["significant"]
    assert not caplog.records
    report = heading_report(HeadingEstimate(0.5, 0.02, 10, 400), 0.2, 0.1, True)
    assert report["significant"]
    assert "heading_offset_deg = 0.60" in caplog.records[-1].getMessage()


@pytest.fixture(scope="module")
def biased_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("heading_bias")
    return simulate(out, SimConfig(seed=2, seconds=25.0, camera=False, labels=False,
                                   heading_bias_deg=0.6)).recording


def _positions(outcome, recording: Path, **kw) -> Evaluation:
    return evaluate(outcome.rows, read_truth(recording.parent / "truth.csv"), range_m=15.0, **kw)


def test_a_replay_takes_the_drives_heading_bias_off_and_reports_the_offset_that_removes_it(
        biased_drive, tmp_path) -> None:
    first = run_replay(biased_drive, tmp_path / "first", progress=False)
    check = first.report["heading_check"]
    assert check["significant"] and check["applied"] and check["trees"] >= 3
    assert abs(check["heading_bias_deg"] - 0.6) < 0.1  # the simulator's stems: within 0.1 deg
    saved = json.loads((tmp_path / "first" / "report.json").read_text())["heading_check"]
    assert saved == check
    # left in, and without the position scatter floor, which catches part of it (below)
    off = EdgeConfig(fusion=FusionConfig(heading_correction=False, position_scatter_floor=False))
    left = run_replay(biased_drive, tmp_path / "left", config=off, progress=False)
    assert not left.report["heading_check"]["applied"]
    # the bias taken off: the trees within 15 m where they are, their ellipses honest again
    taken, kept = _positions(first, biased_drive), _positions(left, biased_drive)
    assert taken.n_matched == kept.n_matched >= 8
    assert kept.position_rmse_m > 0.06 and kept.position_coverage_95 < 0.85
    assert taken.position_rmse_m < 0.04 and taken.position_coverage_95 >= 0.9
    # left in with the floor: the readings' spread as the view turns about the antenna widens
    # the ellipses of the trees it moves (the bias itself stays in the positions)
    floored = run_replay(biased_drive, tmp_path / "floored", progress=False,
                         config=EdgeConfig(fusion=FusionConfig(heading_correction=False)))
    widened = _positions(floored, biased_drive)
    assert widened.position_rmse_m == pytest.approx(kept.position_rmse_m, abs=1e-9)
    assert widened.position_coverage_95 > kept.position_coverage_95
    assert floored.report["uncertainty_budget"]["trees_position_floor_from_scatter"] > 0
    # the rig offset the report names removes it at the source: nothing left to take off
    rig = rig_of(biased_drive)
    assert rig.gnss is not None
    calibrated = replace(rig, gnss=replace(rig.gnss, heading_offset_deg=check["heading_bias_deg"]))
    second = run_replay(biased_drive, tmp_path / "second", rig=calibrated, progress=False)
    after = second.report["heading_check"]
    assert not after["significant"] and not after["applied"]
    assert abs(after["heading_bias_deg"]) < 0.1
    assert after["configured_heading_offset_deg"] == check["heading_bias_deg"]
    assert _positions(second, biased_drive).position_rmse_m < 0.04


def test_a_heading_bias_is_no_gnss_drift_to_the_drift_check() -> None:
    """A receiver fixed to its stated 1.1 cm and a heading 2 deg off: each stem's readings swing
    by decimetres across the line of sight as the vehicle passes, which the drift check would
    read as a GNSS bias the receiver understates. Read with the map's heading correction taken
    off the readings fused before it too (edge.fusion.drift.DriftMoments keep their turns;
    TreeMap.scatter_yaw), the trees show none once it is applied: no batch after it is fused
    with a shown bias, and the ellipses of the trees seen after it are not widened by the
    swing (those seen before, fused wider, stay so)."""
    scans = _scans(_drive_by(-2.0, np.random.default_rng(12)))
    fixed = np.eye(2) * 0.011**2
    tree_map = TreeMap()
    checked_after, applied_ns = 0, None
    for scan in scans:
        applied, before = tree_map.heading_applied, tree_map.drift_checked
        tree_map.update([o for o, _ in scan], fixed, scan[0][1])
        checked_after += bool(applied) and tree_map.drift_checked > before
        if applied_ns is None and tree_map.heading_applied:
            applied_ns = scan[0][0].t_ns
    assert math.degrees(-tree_map.heading_applied) == pytest.approx(-2.0, abs=0.1)
    assert tree_map.drift_checked > 0 and checked_after == 0
    shown = tree_map.shown_bias_var()
    assert shown is not None and shown < 9 * 0.011**2
    # as fused, the same moments show the swing as a bias of several centimetres
    as_fused = [t.drift.drift_variance(t.history.t_ns, tree_map.config.gate_tau_prior_s,
                                       t.history.counts) for t in tree_map.reported()]
    assert np.median([v for v in as_fused if v is not None]) > 9 * 0.011**2
    trees = tree_map.trees()
    assert len(trees) == len(TRUE)
    later = [t for t, track in zip(trees, tree_map.reported(), strict=True)
             if track.first_seen_ns > applied_ns]
    assert len(later) >= 3
    assert max(math.sqrt(np.trace(t.cov_en) / 2) for t in later) < 0.03
    d = [np.array([t.east_m, t.north_m]) - min(TRUE, key=lambda p, t=t: np.hypot(
        p[0] - t.east_m, p[1] - t.north_m)) for t in trees]
    inside = [float(v @ np.linalg.solve(t.cov_en, v)) <= 5.991 for v, t in zip(d, trees,
                                                                              strict=True)]
    assert sum(inside) >= 11


def test_where_a_correction_leaves_the_trees_drifting_their_scatter_is_read_as_fused() -> None:
    """The same drive, the receiver still saying 1.1 cm but drifting by 15 cm (10 s): a
    correction read from these trees takes some of the drift with it, and with it taken off
    they still show far more than the receiver says, so the scatter is read as fused and the
    drift check keeps fusing with what they show. Without the drift (above) the correction is
    what brings the trees within the receiver's sigma, and the scatter is read with it."""
    fixed = np.eye(2) * 0.011**2
    maps = {}
    for drift_m in (0.0, 0.15):
        tree_map = TreeMap()
        for scan in _scans(_drive_by(-2.0, np.random.default_rng(12), drift_m=drift_m)):
            tree_map.update([o for o, _ in scan], fixed, scan[0][1])
        maps[drift_m] = tree_map
    clean, drifting = maps[0.0], maps[0.15]
    assert clean.heading_applied and clean.scatter_yaw() == clean.heading_applied
    assert drifting.heading_applied and drifting.scatter_yaw() == 0.0
    assert drifting.shown_bias_var() > 9 * 0.011**2
    assert drifting.drift_checked > clean.drift_checked
