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

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from edge.pose.quaternion import quat_to_matrix, rot_z, slerp, yaw_zyx
from edge.pose.series import Derived, Series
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
    """Accumulates pose samples and answers ``at(t_ns)``.

    ``heading_sigma_deg`` applies to GNSS headings; IMU yaw and course over ground carry
    ``imu_yaw_sigma_deg`` and ``course_sigma_deg``. With an IMU and GNSS headings the yaw is the
    IMU's held to the headings within ``heading_smooth_s`` (their mean offset). Past the newest
    fix (up to ``max_gap_s``) the pose is extrapolated (``at``); ``covers`` allows that for at
    most ``extrapolate_s``. Samples are kept in growth buffers and a query reads only the samples
    around its times, so the cost of ``at`` does not grow with the length of the drive (the live
    daemon queries it for every rotation for hours, and trims it: ``trim_before``).
    """

    #: how far past a time the IMU attitudes must reach for ``covers`` (ns)
    ATTITUDE_MARGIN_NS = 2_000_000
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
        extrapolate_s: float = 0.15,
        extrapolate_accel_sigma_mps2: float = 1.0,
        heading_smooth_s: float = 1.0,
    ) -> None:
        self._lever = np.zeros(3) if gnss is None else np.asarray(gnss.xyz, float)
        self._offset_ns = 0 if gnss is None else round(gnss.time_offset_s * 1e9)
        self._heading_sigma = np.radians(0.2 if gnss is None else gnss.heading_sigma_deg)
        self._heading_offset_deg = 0.0 if gnss is None else gnss.heading_offset_deg
        self.R_base_imu = None if imu is None else imu.rotation()
        self._max_gap_ns = int(max_gap_s * 1e9)
        self._imu_yaw_sigma = np.radians(imu_yaw_sigma_deg)
        self._course_sigma = np.radians(course_sigma_deg)
        self._min_speed = min_course_speed_mps
        self._extrapolate_ns = int(extrapolate_s * 1e9)
        self._accel_sigma = extrapolate_accel_sigma_mps2
        self._heading_smooth_ns = int(heading_smooth_s * 1e9)
        self._upto: int | None = None  # see causal()
        self._fixes = Series(3 + 4 + 1)  # east, north, up; cov_en (row-major); sigma_up
        self._headings = Series(1)  # ENU yaw of the base x axis, rad
        self._attitudes = Series(4)  # IMU quaternion w, x, y, z (IMU -> ENU)
        # the IMU's yaw at each heading and R_site_base at each fix, computed once the IMU
        # samples bracket their times (see _final): every query reads the same ones again
        self._heading_imu_yaw = Derived()
        self._fix_imu = Derived()

    # -- samples -----------------------------------------------------------------------------
    def add_fix(
        self, t_ns: int, enu: tuple[float, float, float], cov_en: np.ndarray, sigma_up: float
    ) -> None:
        """An antenna position (site ENU m) with its horizontal covariance (m^2)."""
        row = np.concatenate([np.asarray(enu, float), np.asarray(cov_en, float).ravel()])
        if not self._fixes.append(t_ns + self._offset_ns, np.append(row, sigma_up)):
            self._fix_imu.clear()  # out of order: the indices moved

    def add_heading(self, t_ns: int, heading_deg: float) -> None:
        """A GNSS true heading of the base x axis, degrees clockwise from north (the rig's
        ``[gnss] heading_offset_deg`` is taken off it)."""
        yaw = np.pi / 2 - np.radians(heading_deg - self._heading_offset_deg)
        if not self._headings.append(t_ns + self._offset_ns, yaw):
            self._heading_imu_yaw.clear()

    def add_attitude(self, t_ns: int, q_wxyz: tuple[float, float, float, float]) -> None:
        """An IMU orientation quaternion (w, x, y, z) mapping IMU-frame vectors to ENU."""
        if not self._attitudes.append(t_ns, q_wxyz):  # it may fall between two: all anew
            self._heading_imu_yaw.clear()
            self._fix_imu.clear()

    @property
    def has_fix(self) -> bool:
        return len(self._fixes) > 0

    @property
    def span_ns(self) -> tuple[int, int] | None:
        if not len(self._fixes):
            return None
        t, _ = self._fixes.arrays()
        return int(t[0]), int(t[-1])

    def covers(self, t_ns: int) -> bool:
        """Whether the pose at ``t_ns`` is known well enough to use now: inside the fix track,
        or (with an IMU for the attitude) at most ``extrapolate_s`` past the newest fix with
        attitude samples up to ``t_ns``, where ``at`` propagates the last fix with the fixes'
        velocity and the IMU's attitude and grows the covariance (see ``at``). It depends only
        on the samples added so far, i.e. on message order: the same in a replay and live."""
        if not len(self._fixes):
            return False
        t_fix, _ = self._fixes.arrays()
        last = int(t_fix[-1])
        if t_ns <= last:
            return True
        if t_ns - last > self._extrapolate_ns or not self._imu_attitude or len(t_fix) < 2:
            return False
        period = int(t_fix[-1] - t_fix[-2])
        # slower than the horizon: wait for the fix after t_ns (causal); else every fix up to
        # t_ns must be in: the next one on the receiver's grid is after t_ns
        if period > self._extrapolate_ns or last + period <= t_ns:
            return False
        t_att, _ = self._attitudes.arrays()
        # an attitude after the rotation's last firing too (the packet stamped t_ns fires for
        # 1.3 ms more), so every point's slerp has both of its samples
        return int(t_att[-1]) >= t_ns + self.ATTITUDE_MARGIN_NS

    @property
    def _imu_attitude(self) -> bool:
        return len(self._attitudes) > 0 and self.R_base_imu is not None

    @contextmanager
    def causal(self, t_ns: int) -> Iterator[None]:
        """Within the block, ``at`` uses only the fixes and headings at or before ``t_ns``
        (with IMU attitude; without, the block changes nothing): a rotation ending at ``t_ns``
        is deskewed with the fixes up to its end and the IMU-propagated newest of them, whether
        or not a later fix has arrived yet, so the poses it gets depend on the data, not on
        how the GNSS and LiDAR messages interleave (live, that differs from the recording by
        milliseconds). ``covers`` says when every fix up to ``t_ns`` is in. For a receiver
        slower than ``extrapolate_s`` (5 Hz and under), which would be extrapolated a whole
        period (past ``max_gap_s`` at 1 Hz), the block also takes the first fix after ``t_ns``
        and ``covers`` waits for it: the poses are interpolated, as without an IMU."""
        saved = self._upto
        self._upto = self.causal_end(t_ns) if self._imu_attitude else None
        try:
            yield
        finally:
            self._upto = saved

    def causal_end(self, t_ns: int) -> int:
        """The newest fix time (ns) a rotation ending at ``t_ns`` is deskewed with: ``t_ns``, or
        for a receiver slower than the horizon the first fix after it (see causal), which
        ``covers`` has waited for."""
        t_fix, _ = self._fixes.arrays()
        k = int(np.searchsorted(t_fix, t_ns, side="right"))  # the fixes at or before t_ns
        if 2 <= k < len(t_fix) and int(t_fix[k - 1] - t_fix[k - 2]) > self._extrapolate_ns:
            return int(t_fix[k])
        return t_ns

    def trim_before(self, t_ns: int) -> int:
        """Forget the samples older than ``t_ns`` (int64 ns) that no query at or after it
        reads (the live daemon calls this so that hours of driving keep a flat memory; a replay
        keeps the whole track for the time-alignment report). Returns the samples dropped."""
        course = not len(self._headings) and (
            not len(self._attitudes) or self.R_base_imu is None
        )
        keep = self.COURSE_MARGIN + 1 if course else 2
        w = self._heading_smooth_ns  # a query averages the headings (and attitudes) this far back
        fixes = self._fixes.drop_before(t_ns, keep)
        headings = self._headings.drop_before(t_ns - w, keep)
        attitudes = self._attitudes.drop_before(t_ns - w, 2)
        # the cached IMU values stay right where the first IMU sample kept is not after them
        for derived, series, dropped in ((self._fix_imu, self._fixes, fixes),
                                         (self._heading_imu_yaw, self._headings, headings)):
            derived.shift(dropped, self._final(series.arrays()[0])[0] if attitudes else 0)
        return fixes + headings + attitudes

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
        all_t, all_v = self._fixes.arrays()
        n_fix = self._fixes.count_upto(self._upto) or len(all_t)
        first, last = int(all_t[0]), int(all_t[n_fix - 1])
        has_course = not len(self._headings) and (
            not len(self._attitudes) or self.R_base_imu is None
        )
        margin = self.COURSE_MARGIN if has_course else 1
        window = self._fixes.window(t_lo, t_hi, margin, n_fix)
        ft, v = all_t[window], all_v[window]
        enu = v[:, :3]
        rel = (t - ft[0]).astype(float)
        frel = (ft - ft[0]).astype(float)
        antenna = np.stack([np.interp(rel, frel, enu[:, k]) for k in range(3)], axis=1)
        idx = np.minimum(np.searchsorted(ft, t), len(ft) - 1)
        cov = v[idx, 3:7].reshape(-1, 2, 2)
        sigma_up = v[idx, 7]
        valid = (t >= first - self._max_gap_ns) & (t <= last + self._max_gap_ns)
        if len(ft) > 1:
            gap = ft[idx] - ft[np.maximum(idx - 1, 0)]
            valid &= gap <= 2 * self._max_gap_ns
        R, yaw_sigma = self._attitude(t, rel, frel, enu, self._imu_base_and_cache(t))
        if t_hi > last:
            ahead = t > last
            antenna, cov, sigma_up = self._extrapolate(
                t, ahead, n_fix, antenna, cov, sigma_up, R[ahead]
            )
        p_base = antenna - R @ self._lever
        return Poses(t, R, p_base, cov, sigma_up, yaw_sigma, valid)

    def antenna_of(self, poses: Poses) -> np.ndarray:
        """The GNSS antenna's positions (site ENU m, (N, 3)) at base poses from :meth:`at`:
        the lever arm put back (what a heading error turns the scans about)."""
        return poses.p_site_base + poses.R_site_base @ self._lever

    #: fixes (at most, within the last second) whose least-squares slope is the velocity that
    #: propagates the newest fix
    VELOCITY_FIXES = 5

    def _extrapolate(
        self, t: np.ndarray, ahead: np.ndarray, n_fix: int, antenna: np.ndarray,
        cov: np.ndarray, sigma_up: np.ndarray, R_ahead: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Antenna positions past the newest fix: the newest fix moved on at the velocity of
        the last few fixes (least squares, m/s). With IMU attitude that is the base's velocity
        (the fixes less the lever arm rotated by the attitude at each, so the antenna's sway
        as the vehicle rocks is the IMU's, not extrapolated), and the lever arm is put back
        with the attitude ``R_ahead`` at each query. The covariance grows by the velocity's
        variance (from the fixes' own sigmas) times dt^2 plus an unmodelled acceleration
        (``extrapolate_accel_sigma_mps2``) times dt^2 / 2, squared."""
        all_t, all_v = self._fixes.arrays()
        last = int(all_t[n_fix - 1])
        lo = max(n_fix - self.VELOCITY_FIXES, 0)
        lo += int(np.searchsorted(all_t[lo:n_fix], last - 1_000_000_000))  # within 1 s
        ft, enu = all_t[lo:n_fix], all_v[lo:n_fix, :3]
        cov_last, su_last = all_v[n_fix - 1, 3:7].reshape(2, 2), all_v[n_fix - 1, 7]
        imu = self._imu_attitude
        if imu:
            R_imu = self._fix_imu.get(lo, n_fix, lambda: self._final(all_t),
                                      lambda a, b: self._imu_base(all_t[a:b]))
            R_f, _ = self._attitude(ft, ft, ft, enu, R_imu)  # (rel, frel: unused with R_imu)
            enu = enu - R_f @ self._lever  # the base at each fix
        dt = (t[ahead] - last).astype(float) / 1e9
        antenna, cov, sigma_up = antenna.copy(), cov.copy(), sigma_up.astype(float).copy()
        if len(ft) >= 2:
            s = (ft - ft.mean()).astype(float) / 1e9
            sxx = float(s @ s)
            v = (s @ (enu - enu.mean(axis=0))) / sxx  # (3,) m/s
            var_v_en = float(np.trace(cov_last)) / 2 / sxx
            var_v_up = float(su_last) ** 2 / sxx
        else:  # one fix: held, with an unknown velocity of about a walking pace
            v = np.zeros(3)
            var_v_en = var_v_up = 1.0
        antenna[ahead] = enu[-1] + dt[:, None] * v
        if imu:
            antenna[ahead] += R_ahead @ self._lever
        accel = (0.5 * self._accel_sigma * dt**2) ** 2
        cov[ahead] = cov_last + ((var_v_en * dt**2 + accel)[:, None, None] * np.eye(2))
        sigma_up[ahead] = np.sqrt(su_last**2 + var_v_up * dt**2 + accel)
        return antenna, cov, sigma_up

    def _attitude(
        self, t: np.ndarray, rel: np.ndarray, frel: np.ndarray, enu: np.ndarray,
        R_imu: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(R_site_base (N, 3, 3), yaw sigma (N,) rad) at ``t``; ``R_imu``: the IMU's at ``t``
        where the caller has it (else computed here where there is an IMU)."""
        n = len(t)
        t_lo, t_hi = int(t.min()), int(t.max())
        # R_site_base from the IMU: its roll and pitch are kept, its yaw replaced
        if R_imu is None and len(self._attitudes) and self.R_base_imu is not None:
            R_imu = self._imu_base(t)
        if R_imu is not None:
            yaw_imu = yaw_zyx(R_imu)
            yaw = yaw_imu
            yaw_sigma = np.full(n, self._imu_yaw_sigma)
        else:
            yaw = np.zeros(n)
            yaw_sigma = np.full(n, np.pi)
        if len(self._headings) and R_imu is not None:
            yaw = yaw + self._heading_offset(t)
            yaw_sigma = np.full(n, self._heading_sigma)
        elif len(self._headings):
            ht, hy = (a[self._headings.window(t_lo, t_hi)] for a in self.headings())
            yaw = np.interp((t - ht[0]).astype(float), (ht - ht[0]).astype(float), np.unwrap(hy))
            yaw_sigma = np.full(n, self._heading_sigma)
        elif R_imu is None and len(frel) > 1:
            yaw = self._course(rel, frel, enu)
            yaw_sigma = np.full(n, self._course_sigma)
        if R_imu is None:
            return rot_z(yaw), yaw_sigma
        # Rz(yaw) Ry(pitch) Rx(roll) = Rz(yaw - yaw_imu) R_imu: the IMU's roll and pitch kept
        return rot_z(yaw - yaw_imu) @ R_imu, yaw_sigma

    def _heading_offset(self, t: np.ndarray) -> np.ndarray:
        """GNSS heading minus IMU yaw (rad), averaged over the headings within
        ``heading_smooth_s`` of each of ``t`` (the nearest earlier one where none is): the
        yaw is the IMU's, whose short-term changes are precise, held to the GNSS heading, whose
        epoch-to-epoch white noise the average removes. Past the newest heading the same
        average carries the yaw on with the IMU, so an extrapolated pose joins the
        interpolated ones without a step."""
        w = self._heading_smooth_ns
        end = self._headings.count_upto(self._upto) or None
        window = self._headings.window(int(t.min()) - w, int(t.max()) + w, 1, end)
        all_t, all_v = self._headings.arrays()
        ht, hy = all_t[window], all_v[window, 0]
        yaw_imu = self._heading_imu_yaw.get(window.start, window.stop, lambda: self._final(all_t),
                                            lambda a, b: yaw_zyx(self._imu_base(all_t[a:b])))
        d = hy - yaw_imu
        d = d[0] + np.angle(np.exp(1j * (d - d[0])))  # no wrap between samples
        csum = np.concatenate([[0.0], np.cumsum(d)])
        lo = np.searchsorted(ht, t - w, side="left")
        hi = np.searchsorted(ht, t + w, side="right")
        empty = hi <= lo
        lo = np.where(empty, np.maximum(lo - 1, 0), lo)  # lo - 1 < len(ht)
        hi = np.where(empty, lo + 1, hi)
        return (csum[hi] - csum[lo]) / (hi - lo)

    def _final(self, t_samples: np.ndarray) -> tuple[int, int]:
        """The index range of ``t_samples`` (sorted, int64 ns) whose IMU attitude no later IMU
        sample can change: the times from the first IMU sample to before the newest one (the
        slerp's two samples are in; an IMU sample out of order, or a trim, is handled by the
        callers of Derived)."""
        t_att, _ = self._attitudes.arrays()
        lo, hi = np.searchsorted(t_samples, t_att[[0, -1]])
        return int(lo), int(hi)

    def _imu_base_and_cache(self, t: np.ndarray) -> np.ndarray | None:
        """``_imu_base(t)`` (None without an IMU), with the IMU at the headings and fixes that
        have become final since the last query in the same slerp (one call, not three: the
        result of each time is its own, whatever else is in the batch)."""
        if not self._imu_attitude:
            return None
        todo = []  # (cache, its sample times to add, their first index, value of R_site_base)
        for derived, series, value in ((self._heading_imu_yaw, self._headings, yaw_zyx),
                                       (self._fix_imu, self._fixes, None)):
            if len(series):
                times = series.arrays()[0]
                end = self._final(times)[1]
                start = derived.next_missing(end)
                if start is not None:
                    todo.append((derived, times[start:end], start, value))
        if not todo:
            return self._imu_base(t)
        R = self._imu_base(np.concatenate([t, *(item[1] for item in todo)]))
        k = len(t)
        for derived, times, start, value in todo:
            part = R[k : k + len(times)]
            k += len(times)
            derived.put(start, part if value is None else value(part))
        return R[: len(t)]

    def _imu_base(self, t: np.ndarray) -> np.ndarray:
        """(N, 3, 3) R_site_base from the IMU orientations at ``t`` (slerp; held past either
        end)."""
        t_lo, t_hi = int(t.min()), int(t.max())
        at, q = (a[self._attitudes.window(t_lo, t_hi)] for a in self._attitudes.arrays())
        return quat_to_matrix(slerp(at, q, t)) @ self.R_base_imu.T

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
