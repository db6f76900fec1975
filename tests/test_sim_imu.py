"""Simulated Xsens IMU: every Xbus frame passes the drivers' checksum and parser, and carries
values consistent with the simulated motion and the MTi-600-class error budget."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.xsens import MID_MTDATA2, XbusFramer, decode_mtdata2, parse_frame, xbus_message
from edge.sim.imu import G, ImuSimulator
from edge.sim.run import DEFAULT_START_NS
from edge.sim.scene import make_scene
from edge.sim.seeding import generator
from edge.sim.trajectory import Trajectory

SECONDS = 30.0


@pytest.fixture(scope="module")
def sim():
    scene = make_scene(11)
    traj = Trajectory(scene, 1, SECONDS, generator(11, "trajectory", 1))
    imu = ImuSimulator(traj, np.array([0.0, 0.0, 0.5]), np.eye(3), DEFAULT_START_NS, SECONDS,
                       generator(11, "imu", 1))
    return imu, imu.messages(0, int(SECONDS * 1e9))


def test_every_frame_passes_the_checksum_and_decodes(sim):
    _imu, msgs = sim
    assert len(msgs) == int(SECONDS * 100)
    stream = b"".join(m.frame for m in msgs)
    frames = XbusFramer().feed(stream)  # the stream as a serial port would deliver it
    assert frames == [m.frame for m in msgs]
    for m in msgs:
        f = parse_frame(m.frame)  # raises XsensFrameError on a bad checksum
        assert f.mid == MID_MTDATA2
        d = decode_mtdata2(f.payload)
        assert d.skipped == {} and d.unknown_xdis == ()
        assert d.utc_ns == m.sensor_ns and d.utc_valid
        assert xbus_message(m.frame, m.host_ns).sensor_ns == m.sensor_ns
    # one corrupted byte is caught
    bad = bytearray(msgs[0].frame)
    bad[10] ^= 0x40
    with pytest.raises(ValueError):
        parse_frame(bytes(bad))


def test_counters_and_times_advance_like_a_real_unit(sim):
    _imu, msgs = sim
    data = [decode_mtdata2(parse_frame(m.frame).payload) for m in msgs]
    pc = np.array([d.packet_counter for d in data], dtype=np.int64)
    stf = np.array([d.sample_time_fine for d in data], dtype=np.int64)
    assert np.all(np.diff(pc) % 65536 == 1)
    assert np.all(np.diff(stf) % 2**32 == 100)  # 10 kHz ticks at 100 Hz
    t = np.array([m.sensor_ns for m in msgs])
    assert np.all(np.diff(t) == 10_000_000)
    host = np.array([m.host_ns for m in msgs])
    assert np.all(np.diff(host) > 0) and np.all(host > t) and np.all(host - t < 5_000_000)
    assert {d.status_word for d in data} == {3}


def test_values_follow_the_motion_within_the_error_budget(sim):
    imu, msgs = sim
    data = [decode_mtdata2(parse_frame(m.frame).payload) for m in msgs]
    q = np.array([d.quaternion for d in data])
    acc = np.array([d.acceleration for d in data])
    gyr = np.array([d.rate_of_turn for d in data])
    R_meas = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    ang = (Rotation.from_matrix(imu.truth.R).inv() * R_meas).magnitude()
    assert np.rad2deg(ang).max() < 6.0
    assert 0.1 < np.rad2deg(np.sqrt(np.mean(ang**2))) < 3.0  # errors are there, and bounded
    np.testing.assert_allclose(np.linalg.norm(acc, axis=1).mean(), G, atol=0.1)
    acc_err = acc - imu.truth.specific_force
    gyr_err = gyr - imu.truth.rate
    assert 0.002 < acc_err.std(axis=0).max() < 0.02  # ~4e-3 m/s^2 white noise
    assert 3e-4 < gyr_err.std(axis=0).max() < 3e-3  # ~9e-4 rad/s white noise
    # gravity points up in ENU: the measured specific force rotated to ENU is ~ +g on z
    f_enu = R_meas.apply(acc)
    assert np.median(f_enu[:, 2]) == pytest.approx(G, abs=0.2)


def test_a_rotated_mount_turns_the_measured_gravity():
    scene = make_scene(11)
    traj = Trajectory(scene, 1, 5.0, generator(11, "trajectory", 1))
    upside_down = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    imu = ImuSimulator(traj, np.array([0.0, 0.0, 0.5]), upside_down, DEFAULT_START_NS, 5.0,
                       generator(11, "imu", 1))
    acc = np.array([decode_mtdata2(parse_frame(m.frame).payload).acceleration
                    for m in imu.messages(0, 5 * 10**9)])
    assert np.median(acc[:, 2]) == pytest.approx(-G, abs=0.3)  # z points down: reads -g
