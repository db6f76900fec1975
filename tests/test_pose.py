"""Pose from GNSS, heading and IMU; per-point deskew into the site frame."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge.pose import PoseTrack, SiteFrame, lidar_to_site
from edge.rig import GnssRig, ImuRig, LidarRig

T0 = 1_780_000_000_000_000_000
LEVER = (-0.30, 0.10, 1.60)


def test_site_frame_round_trip() -> None:
    site = SiteFrame((60.1, 24.9, 30.0))
    lat, lon, h = site.to_geodetic([0.0, 12.5, -40.0], [0.0, -7.25, 33.0], [0.0, 1.0, -2.0])
    e, n, _ = site.to_enu(lat, lon, h)
    assert e == pytest.approx([0.0, 12.5, -40.0], abs=1e-6)
    assert n == pytest.approx([0.0, -7.25, 33.0], abs=1e-6)
    # one metre north is about 1/111 km of latitude
    assert (lat[1] - 60.1) * 111_400 == pytest.approx(-7.25, rel=0.01)


def drive(track: PoseTrack, velocity=(0.0, 1.0), heading_deg: float | None = 0.0) -> None:
    """Antenna fixes at 10 Hz for 10 s of a straight drive, headings from the receiver."""
    yaw = np.arctan2(velocity[1], velocity[0])
    R = Rotation.from_euler("z", yaw).as_matrix()
    for k in range(101):
        t = T0 + k * 100_000_000
        base = np.array([velocity[0], velocity[1], 0.0]) * k * 0.1
        antenna = base + R @ np.array(LEVER)
        track.add_fix(t, tuple(antenna), np.eye(2) * 1e-4, 0.02)
        if heading_deg is not None:
            track.add_heading(t, heading_deg)


def test_heading_and_lever_arm() -> None:
    track = PoseTrack(GnssRig(LEVER))
    drive(track, velocity=(0.0, 1.0), heading_deg=0.0)  # northwards, heading 0 = north
    poses = track.at(np.array([T0 + 2_050_000_000]))
    assert poses.R_site_base[0] @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-9)
    assert poses.p_site_base[0] == pytest.approx([0.0, 2.05, 0.0], abs=1e-9)
    assert poses.heading_sigma_rad[0] == pytest.approx(np.radians(0.2))
    assert poses.valid.all()
    assert not track.at(np.array([T0 - 2_000_000_000])).valid[0]


def test_course_over_ground_without_heading() -> None:
    track = PoseTrack(GnssRig((0.0, 0.0, 1.0)))
    drive(track, velocity=(1.0, 1.0), heading_deg=None)
    poses = track.at(np.array([T0 + 5_000_000_000]))
    assert poses.R_site_base[0] @ [1, 0, 0] == pytest.approx([0.7071068, 0.7071068, 0], abs=1e-6)
    assert poses.heading_sigma_rad[0] == pytest.approx(np.radians(3.0))


def test_imu_roll_pitch_with_gnss_yaw() -> None:
    imu = ImuRig((0.0, 0.0, 0.5), (0.0, 0.0, 90.0))  # IMU mounted turned 90 deg about z
    track = PoseTrack(GnssRig(LEVER), imu)
    drive(track, velocity=(0.0, 1.0), heading_deg=0.0)
    # vehicle pitched 5 deg nose down, yaw 90 (north); the IMU reports its own orientation
    r_site_base = Rotation.from_euler("ZYX", [np.pi / 2, np.radians(5), 0.0])
    r_site_imu = r_site_base * Rotation.from_matrix(imu.rotation())
    x, y, z, w = r_site_imu.as_quat()
    for k in range(11):
        track.add_attitude(T0 + k * 1_000_000_000, (w, x, y, z))
    R = track.at(np.array([T0 + 3_000_000_000])).R_site_base[0]
    assert pytest.approx(r_site_base.as_matrix(), abs=1e-9) == R


def test_deskew_puts_a_fixed_point_in_one_place_while_driving() -> None:
    lidar = LidarRig((0.25, 0.0, 1.05), (0.0, 0.0, 10.0))
    track = PoseTrack(GnssRig(LEVER))
    drive(track, velocity=(1.5, 0.0), heading_deg=90.0)  # eastwards at 1.5 m/s
    target = np.array([10.0, 5.0, 1.3])
    t = T0 + np.linspace(1e9, 1.1e9, 2000).astype(np.int64)  # one 100 ms sweep
    p_base = np.stack([1.5 * (t - T0) / 1e9, np.zeros(len(t)), np.zeros(len(t))], axis=1)
    R_bl = lidar.rotation()
    in_lidar = (target - p_base - np.array(lidar.xyz)) @ R_bl  # R^T (p - t) row-wise
    site, origin, valid = lidar_to_site(in_lidar, t, track, lidar)
    assert valid.all()
    assert np.abs(site - target).max() < 1e-3  # 1 ms pose grid at 1.5 m/s
    assert origin[:, 0] == pytest.approx(p_base[:, 0] + 0.25, abs=1e-3)
    # without deskew (one pose for the sweep) the same point smears over 15 cm
    single = lidar_to_site(in_lidar, np.full(len(t), t[0]), track, lidar)[0]
    assert np.ptp(single[:, 0]) > 0.14
