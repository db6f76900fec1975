"""Simulated Xsens MTi-600-class IMU/AHRS: MTData2 Xbus frames at 100 Hz.

Each frame carries PacketCounter, SampleTimeFine (10 kHz ticks), UtcTime, the orientation
quaternion (w, x, y, z; sensor to ENU), calibrated acceleration (m/s^2, sensor frame, gravity
included), rate of turn (rad/s, sensor frame) and the StatusWord, written by the drivers' Xbus
encoders. Errors follow an MTi-630 datasheet: gyroscope noise density 0.007 deg/s/sqrt(Hz) and
in-run bias stability 8 deg/h, accelerometer noise density 60 ug/sqrt(Hz) and bias stability
10 ug (white noise over the 50 Hz output bandwidth, bias as a Gauss-Markov process plus a
turn-on offset), orientation errors of 0.2 deg roll/pitch and 1 deg yaw (Gauss-Markov, slowly
varying, as an AHRS filter's are).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.messages import XbusMessage
from drivers.xsens import (
    encode_acceleration,
    encode_packet_counter,
    encode_quaternion,
    encode_rate_of_turn,
    encode_sample_time_fine,
    encode_status_word,
    encode_utc_time,
    mtdata2_frame,
)
from edge.sim.gnss import gauss_markov
from edge.sim.trajectory import Trajectory

G = 9.80665
STATUS_SELFTEST_OK = 0x1
STATUS_FILTER_VALID = 0x2
_BAUD = 921_600


@dataclass(frozen=True)
class ImuSpec:
    """Error parameters of the unit (datasheet values, SI units)."""

    gyro_noise_density: float = np.deg2rad(0.007)  # rad/s/sqrt(Hz)
    gyro_bias_stability: float = np.deg2rad(8.0) / 3600.0  # rad/s
    gyro_turn_on_bias: float = np.deg2rad(0.02)  # rad/s, residual after calibration
    accel_noise_density: float = 60e-6 * G  # m/s^2/sqrt(Hz)
    accel_bias_stability: float = 10e-6 * G  # m/s^2
    accel_turn_on_bias: float = 0.003  # m/s^2
    bias_tau_s: float = 200.0
    roll_pitch_sigma: float = np.deg2rad(0.2)  # rad
    yaw_sigma: float = np.deg2rad(1.0)  # rad
    attitude_tau_s: float = 60.0
    bandwidth_hz: float = 50.0


@dataclass(frozen=True, eq=False)
class ImuTruth:
    """What the unit was fed: sample times (K,) ns, true R_enu_sensor (K, 3, 3), specific force
    (K, 3) m/s^2 and angular rate (K, 3) rad/s in the sensor frame."""

    t_ns: np.ndarray
    R: np.ndarray
    specific_force: np.ndarray
    rate: np.ndarray


class ImuSimulator:
    """All Xbus frames of a run; samples and errors are computed at construction (100 Hz)."""

    def __init__(
        self,
        traj: Trajectory,
        xyz_base_imu: np.ndarray,
        R_base_imu: np.ndarray,
        start_ns: int,
        duration_s: float,
        rng: np.random.Generator,
        *,
        rate_hz: float = 100.0,
        spec: ImuSpec | None = None,
    ) -> None:
        sp = spec or ImuSpec()
        self.start_ns = int(start_ns)
        self.rng = rng
        period_ns = round(1e9 / rate_hz)
        self.period_ns = period_ns
        n = max(1, int(np.ceil(duration_s * 1e9 / period_ns)))  # epochs in [0, duration)
        phase_ns = int(rng.integers(0, period_ns))  # the unit's clock is not aligned to UTC
        t_ns = self.start_ns + phase_ns + np.arange(n, dtype=np.int64) * period_ns
        t_s = (t_ns - self.start_ns) * 1e-9
        R, _vel, f, w = traj.kinematics(t_s, xyz_base_imu, R_base_imu)
        self.truth = ImuTruth(t_ns, R, f, w)
        dt = period_ns * 1e-9
        bw = np.sqrt(sp.bandwidth_hz)
        gyro = (w + rng.normal(0.0, sp.gyro_noise_density * bw, (n, 3))
                + rng.normal(0.0, sp.gyro_turn_on_bias, 3)
                + gauss_markov(rng, n, dt, sp.bias_tau_s, np.full(3, sp.gyro_bias_stability)))
        acc = (f + rng.normal(0.0, sp.accel_noise_density * bw, (n, 3))
               + rng.normal(0.0, sp.accel_turn_on_bias, 3)
               + gauss_markov(rng, n, dt, sp.bias_tau_s, np.full(3, sp.accel_bias_stability)))
        att_err = gauss_markov(rng, n, dt, sp.attitude_tau_s,
                               np.array([sp.yaw_sigma, sp.roll_pitch_sigma, sp.roll_pitch_sigma]))
        ypr = Rotation.from_matrix(R).as_euler("ZYX") + att_err
        q_xyzw = Rotation.from_euler("ZYX", ypr).as_quat()
        q_wxyz = np.column_stack([q_xyzw[:, 3], q_xyzw[:, :3]])
        q_wxyz *= np.where(q_wxyz[:, :1] < 0, -1.0, 1.0)  # w >= 0, as the unit outputs
        self._q = q_wxyz
        self._acc = acc
        self._gyro = gyro
        self._counter0 = int(rng.integers(0, 65536))
        self._stf0 = int(rng.integers(0, 2**31))
        self._last_host = -1

    def frame(self, i: int) -> bytes:
        """The whole Xbus MTData2 frame of sample i."""
        t_ns = int(self.truth.t_ns[i])
        stf = self._stf0 + (i * self.period_ns) // 100_000
        items = [
            encode_packet_counter(self._counter0 + i),
            encode_sample_time_fine(stf),
            encode_utc_time(t_ns),
            encode_quaternion(self._q[i]),
            encode_acceleration(self._acc[i]),
            encode_rate_of_turn(self._gyro[i]),
            encode_status_word(STATUS_SELFTEST_OK | STATUS_FILTER_VALID),
        ]
        return mtdata2_frame(items)

    def messages(self, t0_ns: int, t1_ns: int) -> list[XbusMessage]:
        """XbusMessage of the samples in [t0, t1) ns after the start: ``sensor_ns`` the sample
        time (the UtcTime in the frame), ``host_ns`` after a small USB/serial latency."""
        t = self.truth.t_ns - self.start_ns
        idx = np.nonzero((t >= t0_ns) & (t < t1_ns))[0]
        out = []
        jitter = self.rng.integers(200_000, 1_500_000, len(idx))
        for i, jit in zip(idx, jitter, strict=True):
            raw = self.frame(int(i))
            sensor = int(self.truth.t_ns[i])
            host = sensor + len(raw) * 10 * 1_000_000_000 // _BAUD + int(jit)
            host = max(host, self._last_host + 1)
            self._last_host = host
            out.append(XbusMessage(host_ns=host, sensor_ns=sensor, frame=raw))
        return out
