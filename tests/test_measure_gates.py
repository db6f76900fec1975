"""Quality gates, local ground and breast-height band of edge.measure; rejections by reason."""

from __future__ import annotations

import numpy as np
import pytest

from edge.measure.gates import (
    REASONS,
    GateCounts,
    arc_coverage,
    arc_degrees,
    inner_circle,
    radius_plausibility,
    sector_occupancy,
    slice_agreement,
    too_few_points,
)
from edge.measure.ground import local_ground
from edge.measure.slices import breast_height_band, neighbour_slices
from edge.measure.stem import measure_stem
from edge.measure.types import Rejection, StemObservation, StemPoints


def ring(span_deg, n=40, r=0.2, start=0.0):
    t = np.radians(start) + np.linspace(0, np.radians(span_deg), n)
    return np.column_stack([r * np.cos(t), r * np.sin(t)])


def test_arc_degrees_measures_the_covered_angle():
    assert arc_degrees(ring(90), np.zeros(2)) == pytest.approx(90, abs=0.1)
    assert arc_degrees(ring(359, n=360), np.zeros(2)) == pytest.approx(359, abs=0.1)
    assert arc_degrees(ring(120, start=300), np.zeros(2)) == pytest.approx(120, abs=0.1)


def test_each_gate_names_its_reason_and_passes_good_input():
    c = np.zeros(2)
    assert too_few_points(3, 8) == "too_few_points" and too_few_points(8, 8) is None
    assert arc_coverage(30, 45) == "arc_coverage" and arc_coverage(90, 45) is None
    assert sector_occupancy(ring(20), c, 15, 3) == "sector_occupancy"
    assert sector_occupancy(ring(120), c, 15, 3) is None
    disk = np.random.default_rng(0).uniform(-0.2, 0.2, (200, 2))
    assert inner_circle(disk, c, 0.2, 0.6, 0.1) == "inner_circle"
    assert inner_circle(ring(180), c, 0.2, 0.6, 0.1) is None
    assert radius_plausibility(300, 4, 150) == "radius_plausibility"
    assert radius_plausibility(2, 4, 150) == "radius_plausibility"
    assert radius_plausibility(30, 4, 150) is None
    assert slice_agreement(np.array([30.0, 30.5, 29.8]), np.array([0.5, 0.5, 0.5]), 0.001) is None
    assert slice_agreement(np.array([30.0, 38.0]), np.array([0.5, 0.5]), 0.001) == (
        "slice_agreement"
    )
    assert slice_agreement(np.array([30.0]), np.array([0.5]), 0.001) is None


def test_gate_counts_count_by_reason():
    counts = GateCounts()
    for reason in ["arc_coverage", "arc_coverage", "no_ground"]:
        assert counts.record(Rejection(reason)).reason == reason
    summary = counts.as_dict()
    assert summary["arc_coverage"] == 2 and summary["no_ground"] == 1
    assert summary["observations"] == 0
    assert set(REASONS) <= set(summary)


def test_local_ground_takes_the_low_points_of_the_annulus():
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-1.4, 1.4, (300, 2)), rng.normal(-3.0, 0.02, 300)])
    shrubs = np.column_stack([rng.uniform(-1.4, 1.4, (60, 2)), rng.uniform(-3.0, -2.0, 60)])
    stem = np.column_stack([ring(180, n=100), rng.uniform(-3.0, 0.0, 100)])
    est = local_ground(np.vstack([ground, shrubs, stem]), np.zeros(2), 0.2)
    assert est is not None
    assert abs(est.z + 3.0) < 0.03
    assert est.sigma_m > 0
    assert local_ground(stem, np.zeros(2), 0.2) is None


def test_band_widens_until_it_holds_enough_points():
    h = np.array([1.0, 1.05, 1.12, 1.5, 1.55, 1.58, 1.6, 1.62])
    band = breast_height_band(h, half_width_m=0.1, max_half_width_m=0.3, min_points=5)
    assert band.n >= 5 and band.high_m - 1.3 <= 0.3 + 1e-9
    narrow = breast_height_band(h, half_width_m=0.3, max_half_width_m=0.3, min_points=50)
    assert narrow.n == int(np.sum(np.abs(h - 1.3) <= 0.3))
    slices = neighbour_slices(np.linspace(0.9, 1.7, 81))
    assert [round(s.low_m, 2) for s in slices] == [1.0, 1.2, 1.4]
    assert all(s.n == 20 for s in slices)


def _points(xyz, sensor, ground_z):
    return StemPoints(
        t_ns=1, xyz=xyz, sensor_xyz=np.repeat(sensor[None], len(xyz), axis=0),
        ground_z=ground_z, pose_cov_en=np.eye(2) * 1e-4, pose_bias_cov_en=np.eye(2) * 5e-5,
        heading_sigma_rad=0.003, range_sigma_m=0.02, angle_sigma_rad=0.001,
        extrinsic_sigma_xyz_m=(0.01, 0.01, 0.01), extrinsic_sigma_rpy_rad=(0.002, 0.002, 0.003),
        seg_uncertainty=0.0, detection_score=1.0, box_size_px=None, source="lidar",
    )


def test_measure_stem_rejects_by_reason():
    sensor = np.array([-3.0, 0.0, 1.0])
    few = np.array([[0.0, 0.2, 1.3], [0.1, 0.1, 1.3], [0.2, 0.0, 1.3]])
    assert measure_stem(_points(few, sensor, 0.0)).reason == "too_few_points"
    stem = np.column_stack([ring(140, n=60, start=110), np.linspace(1.0, 1.6, 60)])
    assert measure_stem(_points(stem, sensor, None)).reason == "no_ground"
    sliver = np.column_stack([ring(25, n=30, start=170), np.full(30, 1.3)])
    res = measure_stem(_points(sliver, sensor, 0.0))
    assert isinstance(res, Rejection) and res.reason in ("arc_coverage", "sector_occupancy")
    rng = np.random.default_rng(2)
    disk = np.column_stack([rng.uniform(-0.3, 0.3, (300, 2)), rng.uniform(1.1, 1.5, 300)])
    assert measure_stem(_points(disk, sensor, 0.0)).reason == "inner_circle"
    wall = np.column_stack([ring(100, n=200, r=2.5, start=130), np.linspace(1.2, 1.4, 200)])
    shift = np.array([2.0, 0.0, 0.0])
    res = measure_stem(_points(wall + shift, sensor - 2.5 * shift, 0.0))
    assert isinstance(res, Rejection) and res.reason == "radius_plausibility"
    good = np.column_stack([ring(150, n=90, start=105), np.repeat([1.2, 1.3, 1.4], 30)])
    assert isinstance(measure_stem(_points(good, sensor, 0.0)), StemObservation)
