"""LiDAR-camera association on a scene with known geometry: a stem, a stem behind it, a shrub in
front of it and the ground, seen by the rig's camera and LiDAR from the same vehicle pose."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from drivers.messages import CameraCalibration
from edge.perception.association import AssociationConfig, CameraView, associate, project
from edge.perception.camera_merge import in_view, lidar_outside_camera
from edge.perception.detection import Detection
from edge.perception.lidar_stems import StemCandidate
from edge.rig import CameraRig

CAL = CameraCalibration(1280, 800, 800.0, 800.0, 640.0, 400.0, (-0.05, 0.01, 0.001, -0.001, 0.0))
MOUNT = CameraRig(xyz=(0.30, 0.0, 0.90), rpy_deg=(-90.0, 0.0, -90.0))
LIDAR = np.array([0.25, 0.0, 1.05])  # the LiDAR in the site frame (vehicle at the origin)
STEM = (np.array([8.0, 0.5]), 0.15)  # centre (m), radius (m)
BEHIND = (np.array([11.0, 0.75]), 0.20)
SHRUB = np.array([5.0, 0.31])


def view(yaw_deg: float = 0.0, calib: CameraCalibration = CAL) -> CameraView:
    """The vehicle at the site origin, base x axis at ``yaw_deg`` from east."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return CameraView.from_poses(
        0, R, np.zeros(3), MOUNT.rotation(), np.asarray(MOUNT.xyz), calib
    )


def arc(rng, centre, radius, heights, step_deg=0.2, noise=0.01):
    """LiDAR returns on the near side of a vertical stem, one ring per height."""
    view_dir = np.arctan2(LIDAR[1] - centre[1], LIDAR[0] - centre[0])
    d = np.hypot(*(centre - LIDAR[:2]))
    half = np.arccos(radius / d)
    n = max(int(np.degrees(2 * radius / d) / step_deg), 3)
    out = []
    for z in heights:
        a = view_dir + rng.uniform(-half * 0.95, half * 0.95, n)
        p = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)
        ray = p - LIDAR[:2]
        p += ray / np.linalg.norm(ray, axis=1)[:, None] * rng.normal(0, noise, (n, 1))
        out.append(np.column_stack([p, np.full(n, z)]))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    heights = np.arange(0.35, 2.45, 0.07)
    stem = arc(rng, *STEM, heights)
    behind = arc(rng, *BEHIND, heights)
    shrub = SHRUB + rng.normal(0, 0.06, (300, 2))
    shrub = np.column_stack([shrub, rng.uniform(0.9, 1.5, 300)])
    g = rng.uniform([1, -6], [20, 6], (20000, 2))
    ground = np.column_stack([g, rng.normal(0, 0.02, len(g))])
    xyz = np.concatenate([stem, behind, shrub, ground])
    label = np.concatenate([np.full(len(stem), 1), np.full(len(behind), 2),
                            np.full(len(shrub), 3), np.zeros(len(ground), int)])
    return xyz, np.zeros(len(xyz)), label


def sensors(xyz: np.ndarray) -> np.ndarray:
    return np.broadcast_to(LIDAR, xyz.shape)


def silhouette_box(v: CameraView, centre, radius, z0=0.3, z1=3.0) -> tuple[float, ...]:
    """The pixel box of a vertical cylinder from z0 to z1 (m) seen by the camera ``v``."""
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ring = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)
    pts = np.concatenate([np.column_stack([ring, np.full(len(a), z)]) for z in (z0, z1)])
    uv, ok = project(v.to_camera(pts), v.calibration)
    assert ok.all()
    return (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())


def test_projection_is_opencvs_model_in_continuous_pixels() -> None:
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-3, 3, 500), rng.uniform(-2, 2, 500), rng.uniform(2, 9, 500)])
    uv, ok = project(p, CAL)
    K = np.array([[CAL.fx, 0, CAL.cx], [0, CAL.fy, CAL.cy], [0, 0, 1]])
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, np.asarray(CAL.dist))
    ref = ref.reshape(-1, 2) + 0.5
    assert ok.sum() > 200
    np.testing.assert_allclose(uv[ok], ref[ok], atol=1e-6)
    inside = (ref[:, 0] >= 0) & (ref[:, 0] < 1280) & (ref[:, 1] >= 0) & (ref[:, 1] < 800)
    assert np.array_equal(ok, inside)
    # behind the camera, or far outside the lens' field of view: never valid
    behind = np.array([[0.0, 0.0, -5.0], [40.0, 0.0, 1.0], [0.1, 0.1, 0.05]])
    assert not project(behind, CAL)[1].any()


def test_camera_pose_composes_the_mount_with_the_vehicle_pose() -> None:
    v = view(yaw_deg=90.0)  # vehicle facing north: the camera looks north
    ahead = np.array([[-0.0, 5.3, 0.9]])  # 5 m ahead of the camera (mount 0.3 m forward)
    p = v.to_camera(ahead)
    np.testing.assert_allclose(p[0], [0.0, 0.0, 5.0], atol=1e-9)
    uv, ok = project(p, CAL)
    assert ok[0] and np.allclose(uv[0], [640.5, 400.5])
    right = v.to_camera(np.array([[1.0, 5.3, 0.9]]))  # east is the camera's right (+x)
    assert right[0, 0] > 0.9


@pytest.mark.parametrize("checks", ["finder", "light"])
def test_a_box_selects_the_stem_and_drops_what_is_behind_and_in_front(scene, checks) -> None:
    xyz, gz, label = scene
    v = view()
    box = silhouette_box(v, *STEM)
    # the stem's box overlaps the stem behind it and the shrub in front of it in the image
    for other in (silhouette_box(v, *BEHIND),):
        assert other[0] < box[2] and other[2] > box[0]
    shrub_u = project(v.to_camera(xyz[label == 3]), CAL)[0][:, 0]
    assert ((shrub_u > box[0]) & (shrub_u < box[2])).mean() > 0.3
    rej: Counter[str] = Counter()
    (cand,) = associate(xyz, sensors(xyz), gz, v, [Detection(box, 0.9)],
                        AssociationConfig(shape_checks=checks), rej)
    picked = label[cand.index]
    assert np.all(picked == 1), Counter(picked.tolist())
    assert len(cand.index) > 0.9 * np.sum(label == 1)
    assert np.hypot(cand.east_m - STEM[0][0], cand.north_m - STEM[0][1]) < 0.05
    assert cand.seg_uncertainty < 0.2
    assert cand.detection_score == 0.9
    assert cand.box_size_px == pytest.approx(box[3] - box[1])


def test_the_seg_uncertainty_grows_when_the_box_disagrees_with_the_points(scene) -> None:
    xyz, gz, _ = scene
    v = view()
    x1, y1, x2, y2 = silhouette_box(v, *STEM)
    w = x2 - x1
    cfg = AssociationConfig()
    tight = associate(xyz, sensors(xyz), gz, v, [Detection((x1, y1, x2, y2), 1.0)], cfg,
                      Counter())[0]
    wide = associate(xyz, sensors(xyz), gz, v, [Detection((x1 - w, y1, x2 + w, y2), 1.0)],
                     AssociationConfig(), Counter())[0]
    assert wide.seg_uncertainty > tight.seg_uncertainty + 0.3
    assert wide.seg_uncertainty == pytest.approx(1 - (1 - tight.seg_uncertainty) / 3, abs=0.05)


def test_a_mask_selects_like_the_box_and_measures_against_its_columns(scene) -> None:
    xyz, gz, label = scene
    v = view()
    x1, y1, x2, y2 = silhouette_box(v, *STEM)
    mask = np.zeros((400, 640), bool)  # at half resolution, as the camera intake decodes
    mask[int(y1 / 2):int(np.ceil(y2 / 2)), int(x1 / 2):int(np.ceil(x2 / 2))] = True
    box_wide = (x1 - 60, y1, x2 + 60, y2)  # the box alone would be a poor fit ...
    rej: Counter[str] = Counter()
    (cand,) = associate(xyz, sensors(xyz), gz, v, [Detection(box_wide, 0.8, mask=mask)],
                        AssociationConfig(), rej, mask_scale=2.0)
    assert np.all(label[cand.index] == 1)
    assert cand.seg_uncertainty < 0.25  # ... the mask is what it is measured against


def test_duplicates_and_empty_detections_are_counted(scene) -> None:
    xyz, gz, _ = scene
    v = view()
    box = silhouette_box(v, *STEM)
    sky = (100.0, 10.0, 140.0, 60.0)
    shifted = (box[0] + 2, box[1], box[2] + 2, box[3])
    rej: Counter[str] = Counter()
    found = associate(xyz, sensors(xyz), gz, v, [Detection(sky, 0.9), Detection(box, 0.9),
                                   Detection(shifted, 0.7)], AssociationConfig(), rej)
    assert len(found) == 1 and found[0].detection in (1, 2)
    assert rej["camera_duplicate"] == 1
    assert rej["camera_too_few_points"] == 1
    assert associate(xyz, sensors(xyz), gz, v, [], AssociationConfig(), rej) == []


def test_lidar_stems_outside_the_view_are_kept_and_inside_it_the_camera_decides() -> None:
    v = view()
    cfg = AssociationConfig()
    ahead = StemCandidate(8.0, 0.5, 0.15, 0.0, np.arange(3))
    ahead_missed = StemCandidate(9.0, -1.5, 0.2, 0.0, np.arange(3))
    beside = StemCandidate(0.5, 4.0, 0.2, 0.0, np.arange(3))  # outside the field of view
    behind = StemCandidate(-6.0, 0.0, 0.2, 0.0, np.arange(3))
    assert list(in_view(v, np.array([[8.0, 0.5, 1.3], [0.5, 4.0, 1.3], [-6, 0, 1.3]]), cfg)) == [
        True, False, False]
    xyz = np.zeros((0, 3))
    camera = associate(xyz, xyz, np.zeros(0), v, [], cfg, Counter())
    assert camera == []

    class Cam:  # a camera candidate at the first LiDAR stem
        east_m, north_m, radius_m = 8.02, 0.49, 0.14

    counters: Counter[str] = Counter()
    lidar = [ahead, ahead_missed, beside, behind]
    kept = lidar_outside_camera(v, [Cam], lidar, cfg, keep_in_view=False, counters=counters)
    assert kept == [beside, behind]
    assert counters == Counter(lidar_in_view_matched=1, lidar_in_view_dropped=1,
                               lidar_out_of_view=2)
    kept = lidar_outside_camera(v, [Cam], lidar, cfg, keep_in_view=True, counters=Counter())
    assert kept == [ahead_missed, beside, behind]


@pytest.mark.parametrize("checks", ["finder", "light"])
def test_a_box_over_foliage_alone_gives_no_stem(scene, checks) -> None:
    xyz, gz, label = scene
    v = view()
    shrub = xyz[label == 3]
    uv, _ = project(v.to_camera(shrub), CAL)
    box = (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
    only_shrub = label >= 3  # the stems removed, so nothing stem-like is in the box
    rej: Counter[str] = Counter()
    found = associate(xyz[only_shrub], sensors(xyz[only_shrub]), gz[only_shrub], v,
                      [Detection(box, 0.9)], AssociationConfig(shape_checks=checks), rej)
    assert found == []
    assert sum(n for k, n in rej.items() if k in (
        "camera_not_an_arc", "camera_inner_circle_not_empty", "camera_concave_arc",
        "camera_radius_implausible", "camera_not_vertical", "camera_too_wide")) == 1


def test_light_checks_rank_a_stem_the_lidar_finder_accepted_first(scene) -> None:
    xyz, gz, label = scene
    v = view()
    a, b = silhouette_box(v, *STEM), silhouette_box(v, *BEHIND)
    both = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
    cfg = AssociationConfig(shape_checks="light")
    for centre, radius in (STEM, BEHIND):
        known = [StemCandidate(float(centre[0]), float(centre[1]), radius, 0.0, np.arange(3))]
        (cand,) = associate(xyz, sensors(xyz), gz, v, [Detection(both, 0.9)], cfg, Counter(),
                            lidar_stems=known)
        assert np.hypot(cand.east_m - centre[0], cand.north_m - centre[1]) < 0.05
        assert np.all(label[cand.index] == (1 if radius == STEM[1] else 2))
