"""Occluders beyond a stem's candidate: the window's points in front of it (edge.perception
.occluders) and their use by the extreme-points diameter, ring by ring (edge.measure.extreme)."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.measure.config import MeasureConfig
from edge.measure.occlusion import beam_elevation
from edge.measure.stem import measure_stem
from edge.measure.types import Occluders, StemObservation
from edge.perception.association import AssociationConfig
from edge.perception.lidar_stems import LidarStemConfig
from edge.perception.occluders import FrontPoints
from edge.pipeline.window_stage import WindowJob, WindowSettings, stem_points

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_synth import Defects, synth_stem


def test_the_points_in_front_of_a_stem_are_those_inside_its_cone_from_their_own_firing() -> None:
    # a stem of 0.2 m radius at (10, 0); the sensor at the origin, for the last point 1 m north
    xy = np.array([
        [5.0, 0.0],    # in front, on the bearing
        [5.0, 0.12],   # in front, inside the cone (half-angle 0.02 rad + margin)
        [5.0, 0.5],    # in front, outside the cone
        [12.0, 0.0],   # behind the stem
        [9.9, 0.0],    # the stem's own front: not nearer than its radius
        [5.0, 0.5],    # seen from (0, 1): on the bearing from there
    ])
    sensor = np.zeros((6, 2))
    sensor[5] = (0.0, 1.0)
    front = FrontPoints(np.arange(6) + 100, xy, sensor)
    assert front.in_front_of((10.0, 0.0), 0.2).tolist() == [100, 101, 105]
    # heights: only the slice range above each point's ground, NaN ground left out
    xyz = np.column_stack([xy[:3], [0.5, 1.3, 1.3]])
    kept = FrontPoints.of_window(xyz, np.zeros((3, 3)), np.array([0.0, 0.0, np.nan]), 0.7, 1.9)
    assert kept.index.tolist() == [1] and kept.xy.tolist() == [[5.0, 0.12]]


def _sapling_stems(n: int) -> list:
    """n single-scan stems 4-9 m away with a sapling 0.3-1.5 m in front (measure_synth), their
    candidate cropped to 15 cm outside the stem as the finder crops a column, and the points it
    cropped in front of the stem as the window's occluders."""
    defects = Defects(clutter_prob=1.0, ground_known_prob=1.0)
    rng = np.random.default_rng(2024)
    out = []
    while len(out) < n:
        points, truth = synth_stem(rng, "circle", defects, range_m=float(rng.uniform(4, 9)))
        if not truth.clutter:
            continue
        r = truth.dbh_cm / 200
        dist = np.linalg.norm(points.xyz[:, :2] - truth.centre_en, axis=1)
        near = dist < r + 0.15
        to_stem = np.linalg.norm(truth.centre_en - points.sensor_xyz[:, :2], axis=1)
        to_point = np.linalg.norm(points.xyz[:, :2] - points.sensor_xyz[:, :2], axis=1)
        front = ~near & (to_point < to_stem - r)
        crop = replace(points, xyz=points.xyz[near], sensor_xyz=points.sensor_xyz[near])
        occluders = Occluders(points.xyz[front, :2],
                              beam_elevation(points.xyz[front], points.sensor_xyz[front]),
                              np.zeros(int(front.sum()), np.int64))
        out.append((crop, occluders, truth))
    return out


def test_a_sapling_beyond_the_candidate_hides_the_rings_it_stands_in_front_of() -> None:
    cfg = MeasureConfig()
    hidden, seen = [], []  # the extreme points' error (cm) without the occluders, by what they do
    n_both = same_off_laser = 0
    for crop, occ, truth in _sapling_stems(60):
        alone = measure_stem(crop, cfg)
        told = measure_stem(replace(crop, occluders=occ), cfg)
        # the same points on other lasers (a degree up: between the VLP-16's 2-degree rings)
        off = Occluders(occ.xy, occ.elevation_rad + np.radians(1.0), occ.sweep)
        elsewhere = measure_stem(replace(crop, occluders=off), cfg)
        if not all(isinstance(o, StemObservation) for o in (alone, told, elsewhere)):
            continue
        n_both += 1
        same_off_laser += elsewhere.features["n_rings"] == alone.features["n_rings"]
        error = alone.features["extreme_dbh_cm"] - truth.dbh_cm
        (hidden if told.features["n_rings"] < alone.features["n_rings"] else seen).append(error)
    assert n_both >= 40
    # the sapling stands in front of an edge of some stems' rings: once known they are left out
    assert len(hidden) >= 10
    # an occluder on another laser hides no ring of this one
    assert same_off_laser == n_both
    # and those rings read the silhouette narrow (seeds 2024, 7, 99: -5.3, -3.0, -4.1 cm)
    assert np.mean(hidden) < np.nanmean(seen) - 1.5


def test_the_window_stage_hands_each_candidate_the_points_in_front_of_it() -> None:
    """A window of one stem with a sapling 0.3-1.5 m in front (measure_synth): the finder's
    candidate holds the stem's column, and the window stage gives it the sapling's points."""
    settings = WindowSettings(LidarStemConfig(), AssociationConfig(), True, MeasureConfig(), 0.03,
                              0.0015, (0.01, 0.01, 0.01), (0.002, 0.002, 0.003), 1.0)
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(200):
        p, truth = synth_stem(rng, "circle", Defects(clutter_prob=1.0, ground_known_prob=1.0),
                              range_m=float(rng.uniform(4, 8)))
        n = len(p.xyz)
        job = WindowJob(p.t_ns, p.xyz, p.sensor_xyz, np.zeros(n, np.int64),
                        np.full(n, p.ground_z), p.pose_cov_en, p.heading_sigma_rad)
        found = stem_points(job, settings, Counter(), Counter(), Counter())
        stems = [s for s in found
                 if np.linalg.norm(np.median(s.xyz[:, :2], axis=0) - truth.centre_en) < 0.1]
        if len(stems) != 1:
            continue
        occ = stems[0].occluders
        # the window's points nearer the sensor than the stem's front by 0.3 m, on its bearing
        # within its half-angle, at the measurement's heights: the sapling where it is in the way
        v = p.xyz[:, :2] - p.sensor_xyz[:, :2]
        to_stem = truth.centre_en - p.sensor_xyz[0, :2]
        d = np.linalg.norm(to_stem)
        off = np.abs(np.arctan2(to_stem[0] * v[:, 1] - to_stem[1] * v[:, 0], v @ to_stem))
        h = p.xyz[:, 2] - p.ground_z
        blocking = ((np.linalg.norm(v, axis=1) < d - truth.dbh_cm / 200 - 0.3)
                    & (off < np.arcsin(truth.dbh_cm / 200 / d)) & (h > 0.7) & (h < 1.9))
        if not blocking.any():
            continue
        got = {tuple(q) for q in np.round(occ.xy, 9)}
        assert {tuple(q) for q in np.round(p.xyz[blocking, :2], 9)} <= got
        # none of the candidate's own points (they are its occluders already); each fired on a
        # VLP-16 laser (2 deg apart, the pose and extrinsic errors tilt them a little) in sweep 0
        assert not got & {tuple(q) for q in np.round(stems[0].xyz[:, :2], 9)}
        to_laser = np.degrees(occ.elevation_rad) + 15
        assert np.abs(to_laser - 2 * np.round(to_laser / 2)).max() < 0.5
        assert (occ.sweep == 0).all()
        checked += 1
        if checked == 5:
            break
    assert checked == 5

