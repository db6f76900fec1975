"""LiDAR packets into deskewed scans in the site frame, grouped into measurement windows.

Rotations are cut at the configured azimuth, held until the pose track covers their last firing
(``PoseTrack.covers``: a fix at or after it, or, with an IMU, every fix up to it in and the newest
propagated with the IMU attitude for at most ``extrapolate_s``, so a rotation need not wait for
the next GNSS epoch), decoded in one batch, deskewed point by point (with an IMU, from the fixes
up to the rotation's end only, ``PoseTrack.causal``: the same poses however the GNSS and LiDAR
messages interleave, in a replay or live) and added to the ground map. A window of
``window_scans`` consecutive scans is the unit the stem finder and measurement work on: a VLP-16
puts only one or two rings on a stem's breast-height band per scan, and the vehicle's motion
across a window moves them up and down the stem.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from drivers.messages import LidarPacket
from drivers.velodyne import ScanAssembler, VelodyneDecoder
from edge.perception.ground import GroundMap
from edge.pose import PoseTrack
from edge.pose.deskew import deskew
from edge.pose.local_fit import TrackFit, fit_track
from edge.rig import LidarRig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarConfig:
    """``min_range_m`` keeps the vehicle's own body out; ``pose_wait_s`` is how long a scan may
    wait for the pose to cover it before it is dropped (counted as ``no_pose``).

    ``window_scans`` sweeps are merged into one window as they are while the GNSS horizontal
    sigma is at most ``merge_max_pose_sigma_m``: an RTK-fixed pose moves by millimetres between
    sweeps (unless the fixes jitter from epoch to epoch by over twice that sigma, TrackFit's
    ``epoch_sigma_m``: a receiver that claims a fix it does not have is taken as float; not
    checked at 1 Hz, see ``JITTER_CHECK_MAX_EPOCH_S``). An
    RTK-float or single fix jitters by centimetres within half a second, which would blur a
    stem merged from several sweeps. Such sweeps are merged after their relative offsets
    are taken from a quadratic fit of the last ``track_fit_span_s`` of antenna fixes
    (edge.pose.local_fit) instead of the raw fixes, where that fit places them relative to each
    other to within ``merge_max_relative_sigma_m`` (its own 1-sigma under the fixes' scatter
    about it); where it does not (a single fix's decimetre jitter, a track too short), they are
    measured one by one. ``track_fit_span_s`` 0 turns the fit off. A receiver slower than the
    pose track's extrapolation horizon (5 Hz and under) has its fit run up to the fix after the
    rotation and take at least its five newest fixes, within ``track_fit_max_span_s``: at 1-2
    Hz the span holds too few.

    ``range_sigma_from_fits``: where the stem fits read the LiDAR quieter than the rig's range
    sigma, measure the rest of the run with the sigma they read (edge.pipeline.lidar_noise;
    report.json ``lidar_noise_check``). False: the rig's sigma throughout."""

    cut_angle_deg: float = 0.0
    min_range_m: float = 0.8
    max_range_m: float = 40.0
    window_scans: int = 5
    merge_max_pose_sigma_m: float = 0.03
    track_fit_span_s: float = 2.0
    track_fit_max_span_s: float = 10.0
    merge_max_relative_sigma_m: float = 0.01
    pose_wait_s: float = 2.0
    range_sigma_from_fits: bool = True


@dataclass(frozen=True)
class Scan:
    """One rotation in the site frame: points (N, 3), the LiDAR origin at each point's firing
    (N, 3), and the first/last firing times (int64 ns)."""

    xyz: np.ndarray
    sensor_xyz: np.ndarray
    t_first_ns: int
    t_last_ns: int
    pose_sigma_m: float  # GNSS horizontal 1-sigma at the scan (m)
    antenna_en: np.ndarray  # (2,) the GNSS antenna's east/north the deskew used at mid scan (m)
    mergeable: bool  # whether it may join a window of several scans (LidarConfig)
    track_fit: TrackFit | None  # the fit ending at it, where its fix was not good enough as is

    @property
    def t_mid_ns(self) -> int:
        return (self.t_first_ns + self.t_last_ns) // 2

    @property
    def jitter_m(self) -> float:
        """The fixes' 1-sigma scatter about its track fit (m; 0 without one)."""
        return 0.0 if self.track_fit is None else self.track_fit.sigma_m


@dataclass(frozen=True)
class Window:
    """Consecutive scans merged: what the stem finder and measurement see. ``sweep`` (N,) is
    the index of the scan within the window each point came from. ``pose_jitter_m``: the part
    of the GNSS error (1-sigma per axis, m) that changes from one fix to the next, as the track
    fit measured it (the largest of the scans'; 0 where no scan needed the fit)."""

    xyz: np.ndarray
    sensor_xyz: np.ndarray
    sweep: np.ndarray
    t_first_ns: int
    t_last_ns: int
    pose_jitter_m: float = 0.0

    @property
    def t_mid_ns(self) -> int:
        return (self.t_first_ns + self.t_last_ns) // 2


class LidarIntake:
    """Data packets in, windows out (``push`` returns the windows it completed)."""

    #: fixes a slow receiver's track fit takes at least (the fewest a quadratic with a scatter
    #: takes: 4 s at 1 Hz; more placed 5-scan windows worse on simulated 1-2 Hz drives, the
    #: vehicle's motion over the longer span being less of a quadratic)
    SLOW_FIT_FIXES = 5
    #: the longest fix spacing (s) the fixes' jitter check runs at: 2 Hz (at 1 Hz it read 40
    #: of 592 RTK-fixed scans of a simulated drive as jittering)
    JITTER_CHECK_MAX_EPOCH_S = 0.6

    def __init__(self, rig: LidarRig, track: PoseTrack, ground: GroundMap, config: LidarConfig):
        self.rig = rig
        self.track = track
        self.ground = ground
        self.config = config
        self.assembler = ScanAssembler(config.cut_angle_deg)
        self.decoder = VelodyneDecoder(
            rig.model, min_range_m=config.min_range_m, max_range_m=config.max_range_m
        )
        self.counters: Counter[str] = Counter()
        self._waiting: deque[list[LidarPacket]] = deque()
        self._scans: list[Scan] = []
        self._last_scan: Scan | None = None  # the newest scan formed (expected_window)

    def push(self, packet: LidarPacket) -> list[Window]:
        out: list[Window] = []
        for rotation in self.assembler.push(packet):
            self._waiting.append(rotation)
            self.counters["rotations"] += 1
        out += self._drain(final=False)
        return out

    def expected_window(self) -> tuple[int, int] | None:
        """The window to complete next, as far as it is known yet: (a key of it, its expected
        mid time) in int64 ns, or None. A window of merged scans, from its scans so far (two at
        least; the key: its first point's time): its newest scan's end plus one scan period
        for each scan still to come of ``window_scans``. While scans are not merged (the last
        one's GNSS sigma was over ``merge_max_pose_sigma_m``: each scan is a window), the next
        rotation's (the key: its first packet's time): that time plus half the last scan's
        span."""
        if len(self._scans) >= 2:
            t_first, newest, n = self._scans[0].t_first_ns, self._scans[-1], len(self._scans)
            period = (newest.t_first_ns - t_first) / (n - 1)
            t_last = newest.t_last_ns + int((self.config.window_scans - n) * period)
            return t_first, (t_first + t_last) // 2
        if self._scans or self._last_scan is None:
            return None
        last = self._last_scan
        if last.mergeable:
            return None
        t0 = self._waiting[0][0].sensor_ns if self._waiting else self.assembler.first_packet_ns
        if t0 is None:
            return None
        return t0, t0 + (last.t_last_ns - last.t_first_ns) // 2

    def flush(self) -> list[Window]:
        for rotation in self.assembler.flush():
            self._waiting.append(rotation)
        out = self._drain(final=True)
        if self._scans:
            out.append(self._window())
        return out

    def _drain(self, final: bool) -> list[Window]:
        out: list[Window] = []
        wait_ns = int(self.config.pose_wait_s * 1e9)
        while self._waiting:
            rotation = self._waiting[0]
            last = rotation[-1].sensor_ns
            covered = self.track.covers(last)  # the fixes, or the IMU-propagated last fix
            newest = self._waiting[-1][-1].sensor_ns
            if not covered and not final and newest - last < wait_ns:
                break
            self._waiting.popleft()
            with self.track.causal(last):  # the fixes up to its end, whatever came since
                scan = self._scan(rotation)
            if scan is None:
                continue
            self._last_scan = scan
            if not scan.mergeable:
                if self._scans:
                    out.append(self._window())
                self._scans.append(scan)
                out.append(self._window())
                continue
            self._scans.append(scan)
            if len(self._scans) >= self.config.window_scans:
                out.append(self._window())
        return out

    def _scan(self, rotation: list[LidarPacket]) -> Scan | None:
        cloud = self.decoder.decode(rotation)
        if len(cloud) == 0:
            self.counters["empty_scan"] += 1
            return None
        if not self.track.has_fix:
            self.counters["no_pose"] += 1
            return None
        t_all = cloud.t_ns
        mid_all = (int(t_all.min()) + int(t_all.max())) // 2
        # the pose at the scan's middle comes with the deskew's pose query where it can
        xyz, origin, valid, at_mid = deskew(cloud.xyz, t_all, self.track, self.rig, mid_all)
        n_valid = int(valid.sum())
        if n_valid == 0:
            self.counters["no_pose"] += 1
            return None
        self.counters["scans"] += 1
        self.counters["points"] += n_valid
        if n_valid < len(valid):
            xyz, origin = xyz[valid], origin[valid]
            t = t_all[valid]
            t_first, t_last = int(t.min()), int(t.max())
        else:
            t_first, t_last = int(t_all.min()), int(t_all.max())
        self.ground.add_scan(xyz, origin)
        mid = (t_first + t_last) // 2
        if at_mid is None or mid != mid_all:
            at_mid = self.track.at(np.array([mid]))
        sigma = float(np.sqrt(np.trace(at_mid.cov_en[0]) / 2))
        antenna = self.track.antenna_of(at_mid)[0, :2]
        return Scan(xyz, origin, t_first, t_last, sigma, antenna,
                    *self._merge_check(sigma, mid, t_last))

    def _merge_check(self, pose_sigma_m: float, t_mid_ns: int,
                     t_last_ns: int) -> tuple[bool, TrackFit | None]:
        """(whether a scan may be merged, the track fit ending at it). It may where its fix is
        good enough as it is (LidarConfig; no fit then), or where the track fit places the
        window it may close (``window_scans`` scans back from it, one scan period apart) well
        enough relative to each other."""
        cfg = self.config
        fit = self._track_fit(t_last_ns)
        if pose_sigma_m <= cfg.merge_max_pose_sigma_m:
            # unless the fixes jitter from epoch to epoch by more than twice their sigma (a
            # receiver that says RTK fixed while it wanders as float): then as for float. Not
            # with epochs over JITTER_CHECK_MAX_EPOCH_S apart, where the vehicle's own change of
            # acceleration moves the fixes' second differences by centimetres
            if fit is None or fit.epoch_s > self.JITTER_CHECK_MAX_EPOCH_S or \
                    fit.epoch_sigma_m <= 2.0 * pose_sigma_m:
                return True, None
            self.counters["scans_fix_jitter_over_sigma"] += 1
        if fit is None:
            return False, None
        period = 2 * (t_last_ns - t_mid_ns)
        mids = t_mid_ns - period * np.arange(cfg.window_scans, dtype=np.int64)
        return fit.relative_sigma_m(mids) <= cfg.merge_max_relative_sigma_m, fit

    def _track_fit(self, t_end_ns: int) -> TrackFit | None:
        """The track fit for the rotation ending at ``t_end_ns``: of the fixes up to it, or for
        a slow receiver up to the fix after it (the one its deskew waited for, so the fit is
        interpolated, not extrapolated by up to a period) and at least the ``SLOW_FIT_FIXES``
        newest of them (within ``track_fit_max_span_s``)."""
        cfg = self.config
        if cfg.track_fit_span_s <= 0:
            return None
        t, enu, _, _ = self.track.fixes()
        end = self.track.causal_end(t_end_ns)
        if end == t_end_ns:
            return fit_track(t, enu, t_end_ns, cfg.track_fit_span_s)
        return fit_track(t, enu, end, cfg.track_fit_span_s, min_fixes=self.SLOW_FIT_FIXES,
                         max_span_s=cfg.track_fit_max_span_s)

    def _relative_offsets(self, scans: list[Scan]) -> np.ndarray | None:
        """(k, 2) east/north (m) to add to each scan so that they sit relative to each other
        as the track fit ending at the last one places them (the point-weighted mean offset is
        zero: the window's absolute position stays the fixes'); None where no scan needs it."""
        if len(scans) < 2 or all(s.track_fit is None for s in scans):
            return None
        # the last scan's own fit; fitted here where its fix was good enough as it was
        fit = scans[-1].track_fit or self._track_fit(scans[-1].t_last_ns)
        if fit is None:
            return None
        mids = np.array([s.t_mid_ns for s in scans], np.int64)
        offsets = fit.at(mids) - np.stack([s.antenna_en for s in scans])
        weights = np.array([len(s.xyz) for s in scans], float)
        self.counters["windows_track_fit"] += 1
        return offsets - (weights @ offsets) / weights.sum()

    def _window(self) -> Window:
        scans, self._scans = self._scans, []
        self.counters["windows"] += 1
        offsets = self._relative_offsets(scans)
        xyz = np.concatenate([s.xyz for s in scans])
        sensor_xyz = np.concatenate([s.sensor_xyz for s in scans])
        if offsets is not None:
            shift = np.repeat(offsets, [len(s.xyz) for s in scans], axis=0)
            xyz[:, :2] += shift
            sensor_xyz[:, :2] += shift
        return Window(
            xyz,
            sensor_xyz,
            np.concatenate([np.full(len(s.xyz), k, np.int32) for k, s in enumerate(scans)]),
            scans[0].t_first_ns,
            scans[-1].t_last_ns,
            max(s.jitter_m for s in scans),
        )
