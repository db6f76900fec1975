"""The residual time offset between the GNSS and the IMU, estimated from the data.

The rig's ``[gnss] time_offset_s`` is added to every GNSS stamp; what is left over shows as a
lag between two yaw signals of the same vehicle: the GNSS heading (HDT/THS; see
:func:`check_track` for why the course over ground cannot stand in for it) and the IMU's yaw,
the rate of turn about the site up axis integrated over time (:class:`GyroLog`; without rates,
the AHRS yaw of the orientation quaternions, whose slowly wandering yaw error costs precision).

Model: ``yaw_gnss(t_k) = yaw_imu(t_k + r) + b + d t_k + e_k`` for the GNSS samples k, with ``r``
the residual offset (s), ``b`` a constant yaw bias (mount, HDT baseline), ``d`` the drift of the
integrated gyro bias (both per ``segment_s`` piece) and ``e_k`` noise. ``r`` is the value to ADD
to ``[gnss] time_offset_s``. It minimises the residual sum of squares over a coarse then a fine
grid of lags (the cross-correlation of the two signals, as a least-squares fit), refined to a
sub-millisecond value by a parabola through the three grid points around the minimum. Its 1-sigma
comes from a delete-one-block jackknife over ``blocks`` contiguous time blocks (honest under
noise correlated within a block), never less than the Gauss-Newton sigma
``sigma_e / sqrt(sum((d yaw_imu / dt)^2))``. A drive without yaw changes carries no information
about the lag: the estimate is then marked not observable.

Times are int64 ns; yaw in radians, ENU (counter-clockwise from east).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from drivers import xsens
from edge.pose.track import PoseTrack

_NS = 1_000_000_000
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TimeAlignmentConfig:
    """``max_offset_s``: lags searched (+/-); ``coarse_step_s`` / ``fine_step_s``: grid steps;
    ``blocks``: jackknife blocks; ``segment_s``: length of the pieces that each get their own
    yaw bias and drift; ``min_samples``: fewer GNSS samples give no estimate;
    ``min_yaw_rate_rms``: yaw-rate RMS (rad/s) below which the lag is not observable;
    ``warn_s``: a residual beyond this (and beyond 3 sigma) is logged as a warning."""

    max_offset_s: float = 1.0
    coarse_step_s: float = 0.02
    fine_step_s: float = 0.001
    blocks: int = 10
    segment_s: float = 60.0
    min_samples: int = 50
    min_yaw_rate_rms: float = 0.005
    warn_s: float = 0.02


@dataclass(frozen=True)
class TimeAlignment:
    """The estimate: ``offset_s`` to add to ``[gnss] time_offset_s``, its 1-sigma ``sigma_s``,
    from ``samples`` GNSS samples of ``reference`` ("gnss_heading") against the
    IMU yaw; ``observable`` False when the drive did not turn enough to tell."""

    offset_s: float | None
    sigma_s: float | None
    samples: int
    reference: str
    observable: bool
    yaw_rate_rms: float
    note: str = ""

    def exceeds(self, config: TimeAlignmentConfig) -> bool:
        """Whether the residual is significant and above the warning threshold."""
        if not self.observable or self.offset_s is None or self.sigma_s is None:
            return False
        return abs(self.offset_s) > max(config.warn_s, 3.0 * self.sigma_s)

    def as_dict(self) -> dict[str, object]:
        return {
            "pair": "gnss-imu",
            "offset_s": self.offset_s,
            "sigma_s": self.sigma_s,
            "samples": self.samples,
            "reference": self.reference,
            "observable": self.observable,
            "yaw_rate_rms_rad_s": self.yaw_rate_rms,
            "sign": "add offset_s to rig [gnss] time_offset_s",
            "note": self.note,
        }


def _none(reference: str, samples: int, note: str, rate: float = 0.0) -> TimeAlignment:
    return TimeAlignment(None, None, samples, reference, False, rate, note)


def _costs(
    t_ref: np.ndarray,
    y_ref: np.ndarray,
    t_imu: np.ndarray,
    y_imu: np.ndarray,
    lags_ns: np.ndarray,
    segment: np.ndarray,
    n_segments: int,
    keep: np.ndarray | None = None,
) -> np.ndarray:
    """Residual sum of squares per lag (G,), after removing a constant and a linear drift per
    segment (the yaw bias, the integrated gyro bias); only samples where ``keep``."""
    e = y_ref[None, :] - np.interp(
        (t_ref[None, :] + lags_ns[:, None]).astype(np.float64), t_imu.astype(np.float64), y_imu
    )
    t = (t_ref - t_ref[0]).astype(np.float64) / _NS
    h = np.zeros((len(t), n_segments))
    h[np.arange(len(t)), segment] = 1.0 if keep is None else keep.astype(np.float64)
    n = h.sum(axis=0)
    st, stt = t @ h, (t * t) @ h
    se, see, ste = e @ h, (e * e) @ h, (e * t) @ h
    n_safe = np.maximum(n, 1.0)
    sxx = np.maximum(stt - st**2 / n_safe, 1e-12)
    sxy = ste - st * se / n_safe
    rss = see - se**2 / n_safe - sxy**2 / sxx
    return rss.sum(axis=1)


def _argmin_subsample(cost: np.ndarray, lags: np.ndarray) -> float:
    """The lag of the minimum, refined by a parabola through its neighbours (ns, float)."""
    k = int(np.argmin(cost))
    if k == 0 or k == len(cost) - 1:
        return float(lags[k])
    c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
    denom = c0 - 2.0 * c1 + c2
    step = float(lags[k + 1] - lags[k])
    shift = 0.5 * (c0 - c2) / denom if denom > 0 else 0.0
    return float(lags[k]) + float(np.clip(shift, -1.0, 1.0)) * step


def estimate_offset(
    t_ref_ns: np.ndarray,
    yaw_ref: np.ndarray,
    t_imu_ns: np.ndarray,
    yaw_imu: np.ndarray,
    config: TimeAlignmentConfig | None = None,
    *,
    reference: str = "gnss_heading",
) -> TimeAlignment:
    """The lag r (s) with ``yaw_ref(t) = yaw_imu(t + r) + bias`` (see the module docstring).
    Both yaw series in radians (wrapped or not), times int64 ns, each sorted or not."""
    c = config or TimeAlignmentConfig()
    t_ref, y_ref = np.asarray(t_ref_ns, np.int64), np.asarray(yaw_ref, np.float64)
    t_imu, y_imu = np.asarray(t_imu_ns, np.int64), np.asarray(yaw_imu, np.float64)
    if len(t_imu) < 2:
        return _none(reference, len(t_ref), "no IMU orientation")
    o = np.argsort(t_ref, kind="stable")
    t_ref, y_ref = t_ref[o], np.unwrap(y_ref[o])
    o = np.argsort(t_imu, kind="stable")
    t_imu, y_imu = t_imu[o], np.unwrap(y_imu[o])
    t0 = int(t_imu[0])  # work relative to the IMU start: float64 keeps ns precision
    t_ref, t_imu = t_ref - t0, t_imu - t0
    max_ns = int(c.max_offset_s * _NS)
    inside = (t_ref >= t_imu[0] + max_ns) & (t_ref <= t_imu[-1] - max_ns)
    t_ref, y_ref = t_ref[inside], y_ref[inside]
    n = len(t_ref)
    if n < max(c.min_samples, 2 * c.blocks):
        return _none(reference, n, f"{n} GNSS samples inside the IMU span; need {c.min_samples}")
    rate = np.gradient(y_imu, t_imu.astype(np.float64) / _NS)
    rate_at = np.interp(t_ref.astype(np.float64), t_imu.astype(np.float64), rate)
    rate_rms = float(np.sqrt(np.mean((rate_at - rate_at.mean()) ** 2)))
    if rate_rms < c.min_yaw_rate_rms:
        return _none(reference, n, "the drive did not turn enough to observe a lag", rate_rms)
    block = np.minimum((np.arange(n) * c.blocks) // n, c.blocks - 1)
    span_s = (t_ref[-1] - t_ref[0]) / _NS
    n_seg = max(1, round(span_s / c.segment_s))
    segment = np.minimum(((t_ref - t_ref[0]) / _NS / span_s * n_seg).astype(np.int64), n_seg - 1)
    coarse = np.arange(-max_ns, max_ns + 1, int(c.coarse_step_s * _NS), dtype=np.int64)
    full = _costs(t_ref, y_ref, t_imu, y_imu, coarse, segment, n_seg)
    centre = int(coarse[int(np.argmin(full))])
    half = int(2 * c.coarse_step_s * _NS)
    fine = np.arange(centre - half, centre + half + 1, int(c.fine_step_s * _NS), dtype=np.int64)
    full = _costs(t_ref, y_ref, t_imu, y_imu, fine, segment, n_seg)
    r_ns = _argmin_subsample(full, fine)
    at_edge = abs(r_ns) >= max_ns - c.coarse_step_s * _NS
    jack = np.array(
        [
            _argmin_subsample(
                _costs(t_ref, y_ref, t_imu, y_imu, fine, segment, n_seg, keep=block != k), fine
            )
            for k in range(c.blocks)
        ]
    )
    b = c.blocks
    sigma_jack = math.sqrt((b - 1) / b * float(np.sum((jack - jack.mean()) ** 2))) / _NS
    rss = float(np.min(full))
    sigma_e = math.sqrt(rss / max(n - 2, 1))
    sigma_gn = sigma_e / math.sqrt(float(np.sum((rate_at - rate_at.mean()) ** 2)))
    sigma = max(sigma_jack, sigma_gn)
    note = "the minimum is at the edge of the searched lags" if at_edge else ""
    return TimeAlignment(r_ns / _NS, sigma, n, reference, not at_edge, rate_rms, note)


class GyroLog:
    """Decoded Xsens MTData2 records in (``add``: the ones the pose track's intake decoded);
    the yaw rate about the site up axis out: the rate of turn (sensor frame, rad/s) rotated by
    the record's orientation quaternion (sensor to ENU). Records without both are counted.

    Kept compact for long replays: every ``CHUNK`` records are reduced to their time and up-axis
    rate (16 bytes a record: about 6 MB an hour at 100 Hz)."""

    CHUNK = 4096

    def __init__(self) -> None:
        self._t: list[int] = []
        self._w: list[tuple[float, float, float]] = []
        self._q: list[tuple[float, float, float, float]] = []
        self._chunks: list[tuple[np.ndarray, np.ndarray]] = []  # (t int64 ns, wz rad/s)
        self.skipped = 0

    def add(self, sensor_ns: int, data: xsens.MtData2) -> None:
        if data.rate_of_turn is None or data.quaternion is None:
            self.skipped += 1
            return
        self._t.append(sensor_ns)
        self._w.append(data.rate_of_turn)
        self._q.append(data.quaternion)
        if len(self._t) >= self.CHUNK:
            self._reduce()

    def _reduce(self) -> None:
        """The records held as tuples into one chunk of (time, up-axis rate)."""
        if not self._t:
            return
        q = np.asarray(self._q, np.float64)
        wz = Rotation.from_quat(q[:, [1, 2, 3, 0]]).apply(np.asarray(self._w, np.float64))[:, 2]
        self._chunks.append((np.asarray(self._t, np.int64), wz))
        self._t, self._w, self._q = [], [], []

    def __len__(self) -> int:
        return sum(len(t) for t, _ in self._chunks) + len(self._t)

    def yaw(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (int64 ns, sorted) and the integrated yaw rate (rad, trapezoid, from 0)."""
        self._reduce()
        if not self._chunks:
            return np.zeros(0, np.int64), np.zeros(0)
        t = np.concatenate([c[0] for c in self._chunks])
        wz = np.concatenate([c[1] for c in self._chunks])
        if len(t) < 2:
            return t, np.zeros(len(t))
        order = np.argsort(t, kind="stable")
        t, wz = t[order], wz[order]
        dt = np.diff(t).astype(np.float64) / _NS
        return t, np.concatenate([[0.0], np.cumsum(0.5 * (wz[1:] + wz[:-1]) * dt)])


def _base_yaw_from_imu(track: PoseTrack) -> tuple[np.ndarray, np.ndarray]:
    """The AHRS yaw of the base frame (rad) from the track's IMU orientations."""
    t, q = track.attitudes()
    if len(t) == 0 or track.R_base_imu is None:
        return t, np.zeros(0)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]]) * Rotation.from_matrix(track.R_base_imu.T)
    return t, r.as_euler("ZYX")[:, 0]


def check_track(
    track: PoseTrack, gyro: GyroLog | None = None, config: TimeAlignmentConfig | None = None
) -> TimeAlignment:
    """The residual GNSS-IMU offset of a filled pose track: its GNSS headings against the
    integrated gyro yaw of ``gyro`` (or, without one, the AHRS yaw of the track's IMU
    orientations, whose slowly wandering yaw error makes the estimate less precise).

    Without a GNSS heading (HDT/THS) there is no estimate: the course over ground of an antenna
    ahead of the axle the vehicle turns about leads the heading by about lever / speed seconds
    in every turn, a lag of the vehicle's geometry, not of a clock.
    """
    c = config or TimeAlignmentConfig()
    if gyro is not None and len(gyro) >= 2:
        t_imu, yaw_imu = gyro.yaw()
    else:
        t_imu, yaw_imu = _base_yaw_from_imu(track)
    reference = "gnss_heading"
    t_ref, yaw_ref = track.headings()
    if len(t_ref) < c.min_samples:
        return _none(
            reference, len(t_ref), "no GNSS heading (HDT/THS): the offset is not observable"
        )
    if len(t_imu) < 2:
        return _none(reference, len(t_ref), "no IMU rate of turn or orientation")
    return estimate_offset(t_ref, yaw_ref, t_imu, yaw_imu, c, reference=reference)


def alignment_report(
    track: PoseTrack,
    gyro: GyroLog | None = None,
    configured_s: float = 0.0,
    config: TimeAlignmentConfig | None = None,
) -> dict[str, object]:
    """report.json's ``time_alignment``: :func:`check_track` with the configured GNSS offset;
    logs a warning when the residual is significant and above ``warn_s``."""
    c = config or TimeAlignmentConfig()
    result = check_track(track, gyro, c)
    if result.exceeds(c):
        log.warning(
            "GNSS-IMU time offset: the data say %+.3f s +/- %.3f s beyond the configured "
            "[gnss] time_offset_s = %.3f s; set it to %.3f s in rig.toml",
            result.offset_s,
            result.sigma_s,
            configured_s,
            configured_s + result.offset_s,
        )
    return result.as_dict() | {
        "configured_gnss_time_offset_s": configured_s,
        "warning": result.exceeds(c),
    }
