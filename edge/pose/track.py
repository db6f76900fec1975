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


class _Series:
    """Samples of one source in amortised-growth buffers: int64 stamps and float rows.

    Appends are O(1); a sample older than the newest marks the series for one stable sort at
    the next read (sources deliver in time order, so this is rare). ``window`` gives the index
    range that brackets a set of query times, so a query costs O(log N + window), not O(N).
    """

    def __init__(self, width: int) -> None:
        self._t = np.empty(256, np.int64)
        self._v = np.empty((256, width), float)
        self._n = 0
        self._sorted = True

    def __len__(self) -> int:
        return self._n

    def append(self, t_ns: int, row) -> None:
        if self._n == len(self._t):
            self._t = np.concatenate([self._t, np.empty_like(self._t)])
            self._v = np.concatenate([self._v, np.empty_like(self._v)])
        if self._n and t_ns < self._t[self._n - 1]:
            self._sorted = False
        self._t[self._n] = t_ns
        self._v[self._n] = row
        self._n += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,) int64, values (N, width)) in time order; views, not copies."""
        if not self._sorted:
            order = np.argsort(self._t[: self._n], kind="stable")
            self._t[: self._n] = self._t[: self._n][order]
            self._v[: self._n] = self._v[: self._n][order]
            self._sorted = True
        return self._t[: self._n], self._v[: self._n]

    def window(self, t_min: int, t_max: int, margin: int = 1) -> slice:
        """The slice of samples spanning [t_min, t_max] plus ``margin`` samples either side."""
        t, _ = self.arrays()
        lo = int(np.searchsorted(t, t_min, side="left")) - margin
        hi = int(np.searchsorted(t, t_max, side="right")) + margin
        return slice(max(lo, 0), min(hi, self._n))


class PoseTrack:
    """Accumulates pose samples and answers ``at(t_ns)``.

    ``heading_sigma_deg`` applies to GNSS headings; IMU yaw and course over ground carry
    ``imu_yaw_sigma_deg`` and ``course_sigma_deg``. Samples are kept in growth buffers and a
    query reads only the samples around its times, so the cost of ``at`` does not grow with the
    length of the drive (the live daemon queries it for every rotation for hours).
    """

    #: fixes either side of a query window used for the course over ground (held through stops)
    COURSE_MARGIN = 600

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
        self.R_base_imu = None if imu is None else imu.rotation()
        self._max_gap_ns = int(max_gap_s * 1e9)
        self._imu_yaw_sigma = np.radians(imu_yaw_sigma_deg)
        self._course_sigma = np.radians(course_sigma_deg)
        self._min_speed = min_course_speed_mps
        self._fixes = _Series(3 + 4 + 1)  # east, north, up; cov_en (row-major); sigma_up
        self._headings = _Series(1)  # ENU yaw of the base x axis, rad
        self._attitudes = _Series(4)  # IMU quaternion w, x, y, z (IMU -> ENU)

    # -- samples -----------------------------------------------------------------------------
    def add_fix(
        self, t_ns: int, enu: tuple[float, float, float], cov_en: np.ndarray, sigma_up: float
    ) -> None:
        """An antenna position (site ENU m) with its horizontal covariance (m^2)."""
        row = np.concatenate([np.asarray(enu, float), np.asarray(cov_en, float).ravel()])
        self._fixes.append(t_ns + self._offset_ns, np.append(row, sigma_up))

    def add_heading(self, t_ns: int, heading_deg: float) -> None:
        """A GNSS true heading of the base x axis, degrees clockwise from north."""
        self._headings.append(t_ns + self._offset_ns, np.pi / 2 - np.radians(heading_deg))

    def add_attitude(self, t_ns: int, q_wxyz: tuple[float, float, float, float]) -> None:
        """An IMU orientation quaternion (w, x, y, z) mapping IMU-frame vectors to ENU."""
        self._attitudes.append(t_ns, q_wxyz)

    @property
    def has_fix(self) -> bool:
        return len(self._fixes) > 0

    @property
    def span_ns(self) -> tuple[int, int] | None:
        if not len(self._fixes):
            return None
        t, _ = self._fixes.arrays()
        return int(t[0]), int(t[-1])

    # -- the samples, in time order (read-only views) ----------------------------------------
    def fixes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Antenna fixes: t_ns (N,) int64 (offset applied), enu (N, 3) m, cov_en (N, 2, 2) m^2,
        sigma_up (N,) m."""
        t, v = self._fixes.arrays()
        return t, v[:, :3], v[:, 3:7].reshape(-1, 2, 2), v[:, 7]

    def headings(self) -> tuple[np.ndarray, np.ndarray]:
        """GNSS headings: t_ns (N,) int64 (offset applied), ENU yaw of the base x axis (N,) rad."""
        t, v = self._headings.arrays()
        return t, v[:, 0]

    def attitudes(self) -> tuple[np.ndarray, np.ndarray]:
        """IMU orientations: t_ns (N,) int64, quaternions (N, 4) w, x, y, z (IMU -> ENU)."""
        return self._attitudes.arrays()

    # -- queries -----------------------------------------------------------------------------
    def at(self, t_ns: np.ndarray | int) -> Poses:
        """Base poses at ``t_ns`` (int64 ns). Raises ValueError before the first fix."""
        t = np.atleast_1d(np.asarray(t_ns, np.int64))
        if not len(self._fixes):
            raise ValueError("no GNSS fix yet")
        t_lo, t_hi = int(t.min()), int(t.max())
        all_t, _ = self._fixes.arrays()
        first, last = all_t[0], all_t[-1]
        has_course = not len(self._headings) and (
            not len(self._attitudes) or self.R_base_imu is None
        )
        margin = self.COURSE_MARGIN if has_course else 1
        ft, enu, cov_all, su_all = (a[self._fixes.window(t_lo, t_hi, margin)] for a in self.fixes())
        rel = (t - ft[0]).astype(float)
        frel = (ft - ft[0]).astype(float)
        antenna = np.stack([np.interp(rel, frel, enu[:, k]) for k in range(3)], axis=1)
        idx = np.clip(np.searchsorted(ft, t), 0, len(ft) - 1)
        cov = cov_all[idx]
        sigma_up = su_all[idx]
        valid = (t >= first - self._max_gap_ns) & (t <= last + self._max_gap_ns)
        if len(ft) > 1:
            prev = np.clip(idx - 1, 0, len(ft) - 1)
            gap = ft[idx] - ft[prev]
            valid &= gap <= 2 * self._max_gap_ns
        R, yaw_sigma = self._attitude(t, rel, frel, enu)
        p_base = antenna - R @ self._lever
        return Poses(t, R, p_base, cov, sigma_up, yaw_sigma, valid)

    def _attitude(
        self, t: np.ndarray, rel: np.ndarray, frel: np.ndarray, enu: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        n = len(t)
        t_lo, t_hi = int(t.min()), int(t.max())
        if len(self._attitudes) and self.R_base_imu is not None:
            at, q = (a[self._attitudes.window(t_lo, t_hi)] for a in self._attitudes.arrays())
            rots = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # scipy wants x, y, z, w
            if len(at) > 1:
                tc = np.clip(t, at[0], at[-1])
                r_site_imu = Slerp((at - at[0]).astype(float), rots)((tc - at[0]).astype(float))
            else:
                r_site_imu = Rotation.concatenate([rots[0]] * n)
            r_site_base = r_site_imu * Rotation.from_matrix(self.R_base_imu.T)
            roll_pitch = r_site_base
            yaw = r_site_base.as_euler("ZYX")[:, 0]
            yaw_sigma = np.full(n, self._imu_yaw_sigma)
        else:
            roll_pitch = None
            yaw = np.zeros(n)
            yaw_sigma = np.full(n, np.pi)
        if len(self._headings):
            ht, hy = (a[self._headings.window(t_lo, t_hi)] for a in self.headings())
            yaw = np.interp((t - ht[0]).astype(float), (ht - ht[0]).astype(float), np.unwrap(hy))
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
