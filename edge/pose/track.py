"""The base pose at any time from GNSS, heading and IMU attitude samples.

Frames: positions are site ENU metres; the base frame is REP-103 (x forward, y left, z up);
``R_site_base`` maps base-frame vectors into the site frame. Heading (HDT/THS) is degrees
clockwise from north; the ENU yaw of the base x axis is 90 deg minus the heading.

Attitude: roll and pitch from the IMU when there is one (its quaternion is R_site_imu, Xsens'
sensor-to-ENU convention); yaw from the GNSS heading when the receiver gives one, else the IMU's
yaw, else the course over ground of the GNSS track. Position: the antenna track, linearly
interpolated, minus the lever arm rotated into the site frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from edge.rig import GnssRig, Mount


@dataclass(frozen=True)
class Poses:
    """Base poses at N query times."""

    t_ns: np.ndarray  # (N,) int64
    R_site_base: np.ndarray  # (N, 3, 3)
    p_site_base: np.ndarray  # (N, 3) metres
    cov_en: np.ndarray  # (N, 2, 2) m^2, horizontal position covariance of the antenna fix
    sigma_up: np.ndarray  # (N,) m
    heading_sigma_rad: np.ndarray  # (N,)
    valid: np.ndarray  # (N,) bool: inside the GNSS track (or within max_gap of it)


class PoseTrack:
    """Accumulates pose samples (in time order per source) and answers ``at(t_ns)``.

    ``heading_sigma_deg`` applies to GNSS headings; IMU yaw and course over ground carry
    ``imu_yaw_sigma_deg`` and ``course_sigma_deg``.
    """

    def __init__(
        self,
        gnss: GnssRig | None,
        imu: Mount | None = None,
        *,
        max_gap_s: float = 0.5,
        imu_yaw_sigma_deg: float = 1.0,
        course_sigma_deg: float = 3.0,
        min_course_speed_mps: float = 0.2,
    ) -> None:
        self._lever = np.zeros(3) if gnss is None else np.asarray(gnss.xyz, float)
        self._offset_ns = 0 if gnss is None else round(gnss.time_offset_s * 1e9)
        self._heading_sigma = np.radians(0.2 if gnss is None else gnss.heading_sigma_deg)
        self._R_base_imu = None if imu is None else imu.rotation()
        self._max_gap_ns = int(max_gap_s * 1e9)
        self._imu_yaw_sigma = np.radians(imu_yaw_sigma_deg)
        self._course_sigma = np.radians(course_sigma_deg)
        self._min_speed = min_course_speed_mps
        self._fix_t: list[int] = []
        self._fix_enu: list[tuple[float, float, float]] = []
        self._fix_cov: list[np.ndarray] = []
        self._fix_sigma_u: list[float] = []
        self._head_t: list[int] = []
        self._head_yaw: list[float] = []
        self._att_t: list[int] = []
        self._att_q: list[tuple[float, float, float, float]] = []
        self._cache: dict[str, np.ndarray] | None = None

    # -- samples -----------------------------------------------------------------------------
    def add_fix(
        self, t_ns: int, enu: tuple[float, float, float], cov_en: np.ndarray, sigma_up: float
    ) -> None:
        """An antenna position (site ENU m) with its horizontal covariance (m^2)."""
        self._fix_t.append(t_ns + self._offset_ns)
        self._fix_enu.append(enu)
        self._fix_cov.append(np.asarray(cov_en, float))
        self._fix_sigma_u.append(sigma_up)
        self._cache = None

    def add_heading(self, t_ns: int, heading_deg: float) -> None:
        """A GNSS true heading of the base x axis, degrees clockwise from north."""
        self._head_t.append(t_ns + self._offset_ns)
        self._head_yaw.append(np.pi / 2 - np.radians(heading_deg))
        self._cache = None

    def add_attitude(self, t_ns: int, q_wxyz: tuple[float, float, float, float]) -> None:
        """An IMU orientation quaternion (w, x, y, z) mapping IMU-frame vectors to ENU."""
        self._att_t.append(t_ns)
        self._att_q.append(q_wxyz)
        self._cache = None

    @property
    def has_fix(self) -> bool:
        return bool(self._fix_t)

    @property
    def span_ns(self) -> tuple[int, int] | None:
        return (self._fix_t[0], self._fix_t[-1]) if self._fix_t else None

    # -- queries -----------------------------------------------------------------------------
    def _arrays(self) -> dict[str, np.ndarray]:
        if self._cache is None:
            order = np.argsort(np.asarray(self._fix_t, np.int64), kind="stable")
            self._cache = {
                "t": np.asarray(self._fix_t, np.int64)[order],
                "enu": np.asarray(self._fix_enu, float).reshape(-1, 3)[order],
                "cov": np.asarray(self._fix_cov, float).reshape(-1, 2, 2)[order],
                "su": np.asarray(self._fix_sigma_u, float)[order],
            }
        return self._cache

    def at(self, t_ns: np.ndarray | int) -> Poses:
        """Base poses at ``t_ns`` (int64 ns). Raises ValueError before the first fix."""
        t = np.atleast_1d(np.asarray(t_ns, np.int64))
        a = self._arrays()
        if len(a["t"]) == 0:
            raise ValueError("no GNSS fix yet")
        ft = a["t"]
        rel = (t - ft[0]).astype(float)
        frel = (ft - ft[0]).astype(float)
        antenna = np.stack([np.interp(rel, frel, a["enu"][:, k]) for k in range(3)], axis=1)
        idx = np.clip(np.searchsorted(ft, t), 0, len(ft) - 1)
        cov = a["cov"][idx]
        sigma_up = a["su"][idx]
        valid = (t >= ft[0] - self._max_gap_ns) & (t <= ft[-1] + self._max_gap_ns)
        if len(ft) > 1:
            prev = np.clip(idx - 1, 0, len(ft) - 1)
            gap = ft[idx] - ft[prev]
            valid &= gap <= 2 * self._max_gap_ns
        R, yaw_sigma = self._attitude(t, rel, frel, a["enu"])
        p_base = antenna - R @ self._lever
        return Poses(t, R, p_base, cov, sigma_up, yaw_sigma, valid)

    def _attitude(
        self, t: np.ndarray, rel: np.ndarray, frel: np.ndarray, enu: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        n = len(t)
        if self._att_t and self._R_base_imu is not None:
            at = np.asarray(self._att_t, np.int64)
            order = np.argsort(at, kind="stable")
            at = at[order]
            q = np.asarray(self._att_q, float)[order]
            rots = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # scipy wants x, y, z, w
            if len(at) > 1:
                tc = np.clip(t, at[0], at[-1])
                r_site_imu = Slerp((at - at[0]).astype(float), rots)((tc - at[0]).astype(float))
            else:
                r_site_imu = Rotation.concatenate([rots[0]] * n)
            r_site_base = r_site_imu * Rotation.from_matrix(self._R_base_imu.T)
            roll_pitch = r_site_base
            yaw = r_site_base.as_euler("ZYX")[:, 0]
            yaw_sigma = np.full(n, self._imu_yaw_sigma)
        else:
            roll_pitch = None
            yaw = np.zeros(n)
            yaw_sigma = np.full(n, np.pi)
        if self._head_t:
            ht = np.asarray(self._head_t, np.int64)
            order = np.argsort(ht, kind="stable")
            hy = np.unwrap(np.asarray(self._head_yaw, float)[order])
            yaw = np.interp(
                (t - ht[order][0]).astype(float), (ht[order] - ht[order][0]).astype(float), hy
            )
            yaw_sigma = np.full(n, self._heading_sigma)
        elif roll_pitch is None and len(frel) > 1:
            yaw = self._course(rel, frel, enu)
            yaw_sigma = np.full(n, self._course_sigma)
        if roll_pitch is None:
            return Rotation.from_euler("z", yaw[:, None]).as_matrix().reshape(n, 3, 3), yaw_sigma
        _, pitch, roll = roll_pitch.as_euler("ZYX").T
        R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
        return R.reshape(n, 3, 3), yaw_sigma

    def _course(self, rel: np.ndarray, frel: np.ndarray, enu: np.ndarray) -> np.ndarray:
        """Yaw from the direction of travel, held through stops (speed below the minimum)."""
        d = np.diff(enu[:, :2], axis=0)
        dt = np.diff(frel) / 1e9
        speed = np.hypot(d[:, 0], d[:, 1]) / np.maximum(dt, 1e-9)
        moving = speed >= self._min_speed
        if not moving.any():
            return np.zeros(len(rel))
        mid = (frel[:-1] + frel[1:]) / 2
        course = np.unwrap(np.arctan2(d[moving, 1], d[moving, 0]))
        return np.interp(rel, mid[moving], course)
