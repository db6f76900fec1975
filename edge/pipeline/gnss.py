"""GNSS and IMU messages into the pose track: NMEA epochs to antenna fixes in the site frame,
Xsens orientations to attitude samples."""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from drivers import nmea, xsens
from drivers.messages import NmeaSentence, XbusMessage
from edge.pose import PoseTrack, SiteFrame

log = logging.getLogger(__name__)


class GnssIntake:
    """Parses NMEA sentences, groups them into epochs and adds each valid fix to the track.

    The site origin is ``origin`` or, when None, the first valid fix (CONTRACT). Fixes without
    sigmas (no GST, no HDOP) are counted and skipped: a pose without an honest covariance would
    make every downstream sigma dishonest.
    """

    def __init__(self, track: PoseTrack, origin: tuple[float, float, float] | None) -> None:
        self.track = track
        self.site: SiteFrame | None = None if origin is None else SiteFrame(origin)
        self.epochs = nmea.GnssEpochs()
        self.counters: Counter[str] = Counter()
        self.sigma_sources: Counter[str] = Counter()
        self.fix_qualities: Counter[str] = Counter()

    def push(self, msg: NmeaSentence) -> None:
        try:
            record = nmea.parse(msg.sentence)
        except nmea.NmeaError as exc:
            self.counters[f"nmea_{exc.reason}"] += 1
            return
        for solution in self.epochs.push(record, msg.sensor_ns):
            self._add(solution)

    def flush(self) -> None:
        for solution in self.epochs.flush():
            self._add(solution)

    def _add(self, s: nmea.GnssSolution) -> None:
        if s.sigma_lat_m is None or s.sigma_lon_m is None:
            self.counters["fix_without_sigma"] += 1
            return
        h = 0.0 if s.height_m is None else s.height_m
        if self.site is None:
            self.site = SiteFrame((s.latitude, s.longitude, h))
            log.info("site origin from the first fix: %.8f %.8f %.3f", s.latitude, s.longitude, h)
        e, n, u = self.site.to_enu(s.latitude, s.longitude, h)
        cov = np.diag([s.sigma_lon_m**2, s.sigma_lat_m**2])
        sigma_up = s.sigma_height_m if s.sigma_height_m is not None else 2.0 * s.sigma_lat_m
        self.track.add_fix(s.t_ns, (float(e), float(n), float(u)), cov, sigma_up)
        if s.heading_deg is not None:
            self.track.add_heading(s.t_ns, s.heading_deg)
        self.counters["fixes"] += 1
        self.sigma_sources[s.sigma_source] += 1
        self.fix_qualities[s.fix_quality.name] += 1


class ImuIntake:
    """Xbus frames to attitude samples (orientation quaternions in the ENU frame)."""

    def __init__(self, track: PoseTrack) -> None:
        self.track = track
        self.counters: Counter[str] = Counter()

    def push(self, msg: XbusMessage) -> xsens.MtData2 | None:
        """Adds the frame's orientation to the track; returns the decoded MTData2 record (None
        for another message or a bad frame, counted) for other users of the IMU data."""
        try:
            frame = xsens.parse_frame(msg.frame)
            if frame.mid != xsens.MID_MTDATA2:
                self.counters["other_message"] += 1
                return None
            data = xsens.decode_mtdata2(frame.payload)
        except xsens.XsensError:
            self.counters["bad_frame"] += 1
            return None
        if data.quaternion is None:
            self.counters["no_orientation"] += 1
        elif data.frames.get("quaternion", xsens.CoordFrame.ENU) != xsens.CoordFrame.ENU:
            self.counters["orientation_not_enu"] += 1
        else:
            self.track.add_attitude(msg.sensor_ns, data.quaternion)
            self.counters["attitudes"] += 1
        return data
