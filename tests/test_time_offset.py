"""The GNSS-IMU residual time offset: estimated from the yaw signals, within its (honest) sigma, on
constructed streams and on a simulated drive replayed with a wrong [gnss] time_offset_s."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from drivers.messages import NmeaSentence, XbusMessage
from drivers.xsens import MtData2
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of
from edge.pose.time_offset import (
    GyroLog,
    TimeAlignmentConfig,
    alignment_report,
    estimate_offset,
)
from edge.recording.replay import iter_raw
from edge.sim.run import SimConfig, simulate

NS = 1_000_000_000
T0 = 1_780_000_000 * NS


def _streams(rng: np.random.Generator, lag_s: float, seconds: float = 60.0, turning=True):
    """A wiggling drive's yaw: IMU (integrated gyro: no noise but a drift) at 100 Hz, GNSS
    heading at 10 Hz stamped ``lag_s`` early (its samples show the yaw of t + lag_s), with a bias
    and 0.2 deg white noise."""
    t_imu = T0 + np.arange(0, int(seconds * 100)) * (NS // 100)
    t_gnss = T0 + np.arange(0, int(seconds * 10)) * (NS // 10) + 3_000_000

    def yaw(t):
        s = (t - T0) / NS
        if not turning:
            return np.full(s.shape, 0.3)
        return 0.09 * np.sin(2 * np.pi * s / 19.0) + 0.04 * np.sin(2 * np.pi * s / 7.3 + 1.0)

    y_imu = yaw(t_imu) + 1e-4 * (t_imu - T0) / NS  # integrated gyro bias
    y_gnss = yaw(t_gnss + round(lag_s * NS)) + 0.02 + rng.normal(0, np.radians(0.2), t_gnss.size)
    return t_gnss, y_gnss, t_imu, y_imu


def test_constructed_lag_is_found_within_an_honest_sigma():
    z = []
    for seed in range(16):
        rng = np.random.default_rng(seed)
        lag = rng.uniform(-0.4, 0.4)
        result = estimate_offset(*_streams(rng, lag))
        assert result.observable and result.samples > 400
        assert result.sigma_s is not None and 0 < result.sigma_s < 0.02
        z.append((result.offset_s - lag) / result.sigma_s)
    z = np.array(z)
    assert np.all(np.abs(z) < 4.0), z
    assert 0.4 < np.sqrt(np.mean(z**2)) < 1.7, z


def test_wrapped_yaw_and_unsorted_input_give_the_same_estimate():
    rng = np.random.default_rng(3)
    t_g, y_g, t_i, y_i = _streams(rng, 0.15)
    plain = estimate_offset(t_g, y_g, t_i, y_i)
    order = rng.permutation(len(t_g))
    wrapped = estimate_offset(t_g[order], np.angle(np.exp(1j * (y_g + 3.1)))[order], t_i, y_i)
    assert wrapped.offset_s == pytest.approx(plain.offset_s, abs=1e-6)


def test_a_straight_drive_or_too_few_samples_is_not_observable():
    rng = np.random.default_rng(1)
    straight = estimate_offset(*_streams(rng, 0.1, turning=False))
    assert not straight.observable and straight.offset_s is None
    short = estimate_offset(*_streams(rng, 0.1, seconds=4.0))
    assert not short.observable and "samples" in short.note
    t_g, y_g, _, _ = _streams(rng, 0.0)
    assert not estimate_offset(t_g, y_g, t_g[:1], y_g[:1]).observable


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 40 s simulated drive with GNSS and IMU only (no LiDAR, no camera): its messages, rig."""
    out = tmp_path_factory.mktemp("sim")
    rec = simulate(out, SimConfig(seed=11, seconds=40.0, lidar=False, camera=False)).recording
    msgs = [m for m in iter_raw(rec) if isinstance(m, NmeaSentence | XbusMessage)]
    return msgs, rig_of(rec)


def _check(drive, configured_s: float) -> dict:
    msgs, rig = drive
    rig = replace(rig, gnss=replace(rig.gnss, time_offset_s=configured_s))
    pipeline = Pipeline(rig)
    for m in msgs:
        pipeline.push(m)
    pipeline.finish()
    return alignment_report(pipeline.track, pipeline.gyro, configured_s)


def test_a_wrong_rig_time_offset_is_measured_and_warned_about(drive, caplog):
    right = _check(drive, 0.0)
    assert right["observable"] and right["reference"] == "gnss_heading"
    assert abs(right["offset_s"]) < 3 * right["sigma_s"]
    assert right["warning"] is False
    with caplog.at_level(logging.WARNING):
        wrong = _check(drive, 0.3)
    # the GNSS stamps are 0.3 s late: the residual says to take 0.3 s off again
    assert abs(wrong["offset_s"] - (-0.3)) < 3 * wrong["sigma_s"]
    assert wrong["sigma_s"] < 0.05
    assert wrong["warning"] is True and "time offset" in caplog.text
    assert wrong["configured_gnss_time_offset_s"] == 0.3


def test_the_warning_threshold_needs_significance():
    rng = np.random.default_rng(5)
    result = estimate_offset(*_streams(rng, 0.05))
    assert result.exceeds(TimeAlignmentConfig(warn_s=0.02))
    assert not result.exceeds(TimeAlignmentConfig(warn_s=0.2))


def test_without_a_gnss_heading_there_is_no_estimate(drive):
    """The course over ground is no stand-in: in this drive it leads the heading by ~0.6 s
    (antenna ahead of the turning axle), which would read as a clock offset."""
    msgs, rig = drive
    no_hdt = [m for m in msgs if not (isinstance(m, NmeaSentence) and b"HDT," in m.sentence)]
    assert len(no_hdt) < len(msgs)
    pipeline = Pipeline(rig)
    for m in no_hdt:
        pipeline.push(m)
    pipeline.finish()
    check = alignment_report(pipeline.track, pipeline.gyro, 0.0)
    assert not check["observable"] and check["offset_s"] is None and not check["warning"]
    assert "heading" in check["note"]


def test_the_gyro_log_integrates_the_up_axis_rate_in_time_order_across_its_chunks(monkeypatch):
    """The log keeps (time, up-axis rate) chunks: a vehicle turning at a steady 0.2 rad/s about
    the site up axis, its IMU mounted rolled 90 deg (the rate of turn in the sensor's y), its
    records added out of order and across several chunks, integrates to 0.2 rad/s x elapsed
    time; records without a quaternion are counted, not kept."""
    monkeypatch.setattr(GyroLog, "CHUNK", 7)
    s = np.sqrt(0.5)
    roll90 = (s, s, 0.0, 0.0)  # w, x, y, z: sensor y -> ENU up
    t = T0 + np.arange(50) * (NS // 100)
    order = np.random.default_rng(4).permutation(50)
    log = GyroLog()
    for k in order:
        log.add(int(t[k]), MtData2(rate_of_turn=(0.0, 0.2, 0.0), quaternion=roll90))
    log.add(int(T0), MtData2(rate_of_turn=(0.0, 0.2, 0.0)))
    times, yaw = log.yaw()
    assert len(log) == 50 and log.skipped == 1
    assert np.array_equal(times, t)
    np.testing.assert_allclose(yaw, 0.2 * (t - T0) / NS, atol=1e-12)
    log.add(int(t[-1] + NS // 100), MtData2(rate_of_turn=(0.0, 0.2, 0.0), quaternion=roll90))
    assert len(log.yaw()[0]) == 51
