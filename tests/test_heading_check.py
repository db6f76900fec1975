"""The heading check (edge.fusion.heading_check): a heading bias read back from the trees'
readings, on synthetic drive-bys and through a whole replay of a simulated drive."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edge.fusion.heading_check import HeadingCheck, heading_report
from edge.fusion.synthetic import T0_NS, observation
from edge.pipeline.run import rig_of, run_replay
from edge.sim.run import SimConfig, simulate

NS = 1_000_000_000
SPEED_MPS = 1.0


def _drive_by(check: HeadingCheck, heading_bias_deg: float, rng: np.random.Generator, *,
              trees: int = 12, sigma_m: float = 0.02, split_at: int | None = None,
              common_m: float = 0.0) -> None:
    """Trees 3-9 m left and right of a lane along +E, each read every 0.5 s while it is within
    10 m, every reading turned by the heading bias about the antenna (on the lane, at E = v t)
    and given noise; ``common_m``: a position error common to a tree's readings (a GNSS bias,
    a stem shape), which the check must not take for a turn. With ``split_at``, each tree's
    readings from that one on go to a second track, merged into the first at the end."""
    yaw = -math.radians(heading_bias_deg)  # the yaw error of a heading read too high
    turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    for k in range(trees):
        tree = np.array([4.0 + 5.0 * k, (3.0 + 0.5 * k) * (-1) ** k])
        offset = rng.normal(0.0, common_m, 2)
        readings = 0
        for t in np.arange(0.0, 80.0, 0.5):
            antenna = np.array([SPEED_MPS * t, 0.0])
            if np.hypot(*(tree - antenna)) > 10.0:
                continue
            seen = antenna + turn @ (tree - antenna) + offset + rng.normal(0.0, sigma_m, 2)
            obs = observation(T0_NS + int(t * NS), seen[0], seen[1], 30.0,
                              sigma_pos_random_m=sigma_m)
            second = split_at is not None and readings >= split_at
            check.add(obs, 1000 + k if second else k, antenna)
            readings += 1
        if split_at is not None:
            check.merged(k, 1000 + k)


@pytest.mark.parametrize("bias_deg", [0.0, 0.6, -1.5])
def test_the_check_reads_back_the_heading_bias_that_turned_the_readings(bias_deg) -> None:
    rng = np.random.default_rng(7)
    check = HeadingCheck()
    _drive_by(check, bias_deg, rng, common_m=0.05)
    est = check.estimate(list(range(12)))
    assert est is not None and est.trees == 12
    assert abs(est.bias_deg - bias_deg) < 3 * est.sigma_deg
    assert est.sigma_deg < 0.1  # 12 trees, 2 cm readings
    assert est.sigma_deg >= HeadingCheck.SIGMA_FLOOR_DEG


def test_a_tree_split_into_two_tracks_and_merged_counts_as_one() -> None:
    whole, split = HeadingCheck(), HeadingCheck()
    _drive_by(whole, 0.8, np.random.default_rng(3))
    _drive_by(split, 0.8, np.random.default_rng(3), split_at=10)
    a, b = whole.estimate(list(range(12))), split.estimate(list(range(12)))
    assert a is not None and b is not None
    assert b.observations == a.observations and b.trees == a.trees
    assert b.bias_deg == pytest.approx(a.bias_deg, abs=1e-9)


def test_a_tree_that_disagrees_with_the_others_is_left_out() -> None:
    check = HeadingCheck()
    _drive_by(check, 0.5, np.random.default_rng(5))
    # a bush read as a stem: its readings swing across the line of sight as a 10 deg turn would
    _drive_by(bush := HeadingCheck(), 10.0, np.random.default_rng(6), trees=1)
    check._trees[99] = bush._trees[0]
    est = check.estimate([*range(12), 99])
    assert est is not None and est.trees == 12
    assert abs(est.bias_deg - 0.5) < 3 * est.sigma_deg


def test_with_too_few_trees_there_is_no_estimate_and_the_report_says_why() -> None:
    check = HeadingCheck()
    _drive_by(check, 1.0, np.random.default_rng(1), trees=2)
    assert check.estimate([0, 1]) is None
    report = heading_report(None, 0.2, 0.0)
    assert report["heading_bias_deg"] is None and "too few trees" in str(report["reason"])


def test_only_a_bias_beyond_three_sigma_and_twice_the_stated_sigma_is_significant(caplog) -> None:
    from edge.fusion.heading_check import HeadingEstimate

    assert not heading_report(HeadingEstimate(0.35, 0.02, 10, 400), 0.2, 0.0)["significant"]
    assert not heading_report(HeadingEstimate(0.5, 0.2, 10, 400), 0.2, 0.0)["significant"]
    assert not caplog.records
    report = heading_report(HeadingEstimate(0.5, 0.02, 10, 400), 0.2, 0.1)
    assert report["significant"]
    assert "heading_offset_deg = 0.60" in caplog.records[-1].getMessage()


@pytest.fixture(scope="module")
def biased_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("heading_bias")
    return simulate(out, SimConfig(seed=2, seconds=25.0, camera=False, labels=False,
                                   heading_bias_deg=0.6)).recording


def test_a_replay_reports_the_drives_heading_bias_and_the_offset_that_removes_it(
        biased_drive, tmp_path) -> None:
    first = run_replay(biased_drive, tmp_path / "first", progress=False).report["heading_check"]
    assert first["significant"] and first["trees"] >= 3
    assert abs(first["heading_bias_deg"] - 0.6) < 0.1  # the simulator's stems: within 0.1 deg
    rig = rig_of(biased_drive)
    assert rig.gnss is not None
    calibrated = replace(rig, gnss=replace(rig.gnss,
                                           heading_offset_deg=first["heading_bias_deg"]))
    second = run_replay(biased_drive, tmp_path / "second", rig=calibrated, progress=False)
    check = second.report["heading_check"]
    assert not check["significant"] and abs(check["heading_bias_deg"]) < 0.1
    assert check["configured_heading_offset_deg"] == first["heading_bias_deg"]
    saved = json.loads((tmp_path / "second" / "report.json").read_text())["heading_check"]
    assert saved == check
