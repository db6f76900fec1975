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


def _imu_track(yaw_rate: float = 0.0, seconds: float = 10.0) -> tuple[PoseTrack, ImuRig]:
    """A base turning at ``yaw_rate`` rad/s from yaw 90 deg (north) while driving at 1 m/s along
    its heading: fixes and GNSS headings at 10 Hz for ``seconds``, IMU attitude at 100 Hz for
    0.3 s longer (the IMU is ahead of the GNSS, whose epochs arrive late)."""
    imu = ImuRig((0.0, 0.0, 0.5), (0.0, 0.0, 90.0))
    track = PoseTrack(GnssRig(LEVER), imu)
    n_fix = int(seconds * 10) + 1
    for k in range(int(seconds * 100) + 31):
        t = k * 0.01
        r_site_base = Rotation.from_euler("z", np.pi / 2 + yaw_rate * t)
        x, y, z, w = (r_site_base * Rotation.from_matrix(imu.rotation())).as_quat()
        track.add_attitude(T0 + k * 10_000_000, (w, x, y, z))
    for k in range(n_fix):
        t = k * 0.1
        yaw = np.pi / 2 + yaw_rate * t
        base = np.array([0.0, t, 0.0])  # 1 m/s north (the heading's turn is small)
        antenna = base + Rotation.from_euler("z", yaw).as_matrix() @ np.array(LEVER)
        track.add_fix(T0 + k * 100_000_000, tuple(antenna), np.eye(2) * 1e-4, 0.02)
        track.add_heading(T0 + k * 100_000_000, 90.0 - np.degrees(yaw))
    return track, imu


def test_covers_extrapolates_only_with_the_imu_and_a_short_horizon() -> None:
    last = T0 + 10_000_000_000
    no_imu = PoseTrack(GnssRig(LEVER))
    drive(no_imu)
    assert no_imu.covers(last) and not no_imu.covers(last + 1)
    track, _ = _imu_track()
    assert track.covers(last + 60_000_000)  # IMU samples reach it, within 150 ms
    assert track.covers(last + 99_000_000)
    # the next fix on the 10 Hz grid may be at or before it: wait for it
    assert not track.covers(last + 100_000_000)
    late = PoseTrack(GnssRig(LEVER), ImuRig((0, 0, 0), (0, 0, 0)), extrapolate_s=0.15)
    for k in range(10):  # a 5 Hz receiver, slower than the horizon: it waits for the next fix
        late.add_fix(T0 + k * 200_000_000, (0.0, 0.0, 0.0), np.eye(2) * 1e-4, 0.02)
    late.add_attitude(T0 + 2_100_000_000, (1.0, 0.0, 0.0, 0.0))
    assert not late.covers(T0 + 1_810_000_000)
    late.add_fix(T0 + 2_000_000_000, (0.0, 0.0, 0.0), np.eye(2) * 1e-4, 0.02)
    assert late.covers(T0 + 1_950_000_000) and not late.covers(T0 + 2_010_000_000)
    short = PoseTrack(GnssRig(LEVER), ImuRig((0, 0, 0), (0, 0, 0)), extrapolate_s=0.0)
    drive(short)
    short.add_attitude(last + 50_000_000, (1.0, 0.0, 0.0, 0.0))
    assert not short.covers(last + 10_000_000)
    assert not PoseTrack(GnssRig(LEVER)).covers(T0)


def test_extrapolated_pose_moves_on_and_grows_its_covariance() -> None:
    track, _ = _imu_track()
    last = T0 + 10_000_000_000
    inside = track.at(np.array([last]))
    ahead = track.at(np.array([last + 50_000_000, last + 150_000_000]))
    # 1 m/s north: the pose moves on (not held at the last fix)
    assert ahead.p_site_base[:, 1] == pytest.approx(inside.p_site_base[0, 1] + [0.05, 0.15],
                                                    abs=1e-6)
    assert ahead.valid.all()
    var_in = np.trace(inside.cov_en[0]) / 2
    var_ahead = np.trace(ahead.cov_en, axis1=1, axis2=2) / 2
    assert var_in < var_ahead[0] < var_ahead[1]
    # velocity from 5 fixes 0.1 s apart with 1 cm sigma: sigma_v = 0.01 / sqrt(0.1) m/s
    expected = 1e-4 + 1e-3 * 0.15**2 + (0.5 * 1.0 * 0.15**2) ** 2
    assert var_ahead[1] == pytest.approx(expected, rel=1e-6)
    assert ahead.sigma_up[1] > inside.sigma_up[0]


def test_extrapolated_yaw_follows_the_imu_turn() -> None:
    rate = 0.5  # rad/s
    track, _ = _imu_track(yaw_rate=rate)
    last = T0 + 10_000_000_000
    R = track.at(np.array([last + 120_000_000])).R_site_base[0]
    yaw = np.arctan2(R[1, 0], R[0, 0])
    # the GNSS heading ends at 90 deg + 5 rad; 120 ms later the IMU has turned 0.06 rad more
    want = np.angle(np.exp(1j * (np.pi / 2 + rate * 10.12)))
    assert yaw == pytest.approx(want, abs=1e-6)


def test_trim_before_keeps_the_queries_after_it_and_bounds_the_buffers() -> None:
    track, _ = _imu_track(yaw_rate=0.1, seconds=60.0)
    t = T0 + np.arange(40_000_000_000, 60_000_000_000, 7_000_000, dtype=np.int64)
    before = track.at(t)
    n_att = len(track.attitudes()[0])
    dropped = track.trim_before(int(t[0]))
    assert dropped > 0 and len(track.attitudes()[0]) < n_att / 2
    after = track.at(t)
    for a, b in zip(
        (before.R_site_base, before.p_site_base, before.cov_en, before.heading_sigma_rad),
        (after.R_site_base, after.p_site_base, after.cov_en, after.heading_sigma_rad),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert after.valid.all()
    assert not track.at(np.array([T0 + 1_000_000_000])).valid[0]  # forgotten
    assert track.trim_before(int(t[0])) == 0


def test_a_1_hz_receiver_interpolates_between_the_fixes_around_a_rotation() -> None:
    """At 1 Hz a rotation half a second after a fix would be extrapolated past max_gap_s (its
    pose invalid) with a covariance grown by the unmodelled acceleration. It is deskewed with
    the fix after it as well: the poses are those of the straight line between the two fixes,
    valid, with the fixes' covariance, and the same whether later fixes came yet or not."""
    def one_hz(seconds: int) -> PoseTrack:
        track = PoseTrack(GnssRig((0.0, 0.0, 0.0)), ImuRig((0, 0, 0), (0, 0, 0)))
        for k in range(seconds + 1):
            track.add_fix(T0 + k * 1_000_000_000, (0.0, 1.0 * k, 0.0), np.eye(2) * 1e-4, 0.02)
            track.add_heading(T0 + k * 1_000_000_000, 0.0)
        for k in range(100 * seconds + 1):
            track.add_attitude(T0 + k * 10_000_000, (1.0, 0.0, 0.0, 0.0))
        return track

    end = T0 + 5_700_000_000
    t = np.linspace(end - 100_000_000, end, 20).astype(np.int64)
    early, later = one_hz(5), one_hz(8)
    assert not early.covers(end)  # the fix after it has not come
    early.add_fix(T0 + 6_000_000_000, (0.0, 6.0, 0.0), np.eye(2) * 1e-4, 0.02)
    early.add_heading(T0 + 6_000_000_000, 0.0)
    assert early.covers(end)
    with early.causal(end):
        a = early.at(t)
    with later.causal(end):
        b = later.at(t)
    assert a.valid.all()
    np.testing.assert_allclose(a.p_site_base[:, 1], (t - T0) / 1e9, atol=1e-9)  # 1 m/s north
    np.testing.assert_allclose(a.cov_en, np.broadcast_to(np.eye(2) * 1e-4, a.cov_en.shape))
    np.testing.assert_array_equal(a.p_site_base, b.p_site_base)
    np.testing.assert_array_equal(a.R_site_base, b.R_site_base)


def test_causal_poses_do_not_depend_on_whether_the_next_fix_came_yet() -> None:
    """A rotation ending 60 ms after a fix gets the same poses whether the next fix (40 ms
    after its end) arrived before the rotation was deskewed or after: live, that order
    differs from the recording's by milliseconds."""
    early, _ = _imu_track(yaw_rate=0.3, seconds=10.0)
    late, _ = _imu_track(yaw_rate=0.3, seconds=10.1)  # one fix (and heading) more
    end = T0 + 10_060_000_000
    t = np.linspace(end - 100_000_000, end, 50).astype(np.int64)
    with early.causal(end):
        a = early.at(t)
    with late.causal(end):
        b = late.at(t)
    np.testing.assert_array_equal(a.p_site_base, b.p_site_base)
    np.testing.assert_array_equal(a.R_site_base, b.R_site_base)
    np.testing.assert_array_equal(a.cov_en, b.cov_en)
    outside = late.at(t)  # interpolated to the later fix: not the same numbers
    assert np.abs(outside.p_site_base - b.p_site_base).max() > 0
    no_imu = PoseTrack(GnssRig(LEVER))
    drive(no_imu)
    with no_imu.causal(T0 + 5_050_000_000):  # without an IMU: interpolation as before
        inside = no_imu.at(np.array([T0 + 5_050_000_000]))
    assert inside.p_site_base[0, 1] == pytest.approx(5.05, abs=1e-9)
