"""The Pipeline: the one place that wires the stages together. A RawSink, fed message by
message, the same object in a replay and in the live daemon.

LiDAR packets -> rotations -> deskewed scans (pose from GNSS/heading/IMU) -> windows -> stem
candidates (LiDAR-only finder) -> breast-height measurement with its uncertainty budget ->
per-tree fusion. NMEA and Xbus messages feed the pose track; camera frames are counted until the
camera path lands.
"""

from __future__ import annotations

import logging
import time
from collections import Counter

import numpy as np

from drivers.messages import (
    VELODYNE_DATA_PORT,
    CameraFrame,
    LidarPacket,
    NmeaSentence,
    RawMessage,
    XbusMessage,
)
from edge.fusion.treemap import TreeMap
from edge.measure.stem import measure_stem
from edge.measure.types import Rejection, StemObservation, StemPoints
from edge.perception.ground import GroundMap
from edge.perception.lidar_stems import find_stems
from edge.pipeline.config import EdgeConfig
from edge.pipeline.gnss import GnssIntake, ImuIntake
from edge.pipeline.lidar import LidarIntake, Window
from edge.pose import PoseTrack, SiteFrame
from edge.rig import Rig

log = logging.getLogger(__name__)


class Pipeline:
    """Raw messages in (``push``), trees out (``tree_map``); ``finish`` flushes what is held."""

    def __init__(
        self,
        rig: Rig,
        config: EdgeConfig | None = None,
        *,
        site_origin: tuple[float, float, float] | None = None,
    ) -> None:
        self.rig = rig
        self.config = config or EdgeConfig()
        c = self.config
        self.track = PoseTrack(rig.gnss, rig.imu)
        self.ground = GroundMap(c.ground)
        self.gnss = GnssIntake(self.track, site_origin)
        self.imu = ImuIntake(self.track)
        self.lidar = LidarIntake(rig.lidar, self.track, self.ground, c.lidar)
        self.tree_map = TreeMap(c.fusion)
        self.counters: Counter[str] = Counter()
        self.rejections: Counter[str] = Counter()
        self.observations: list[StemObservation] = []
        self.timings: Counter[str] = Counter()

    @property
    def site(self) -> SiteFrame | None:
        return self.gnss.site

    def push(self, msg: RawMessage) -> None:
        match msg:
            case LidarPacket(port=port) if port == VELODYNE_DATA_PORT:
                start = time.perf_counter()
                windows = self.lidar.push(msg)
                self.timings["lidar"] += time.perf_counter() - start
                for window in windows:
                    self._process(window)
            case LidarPacket():
                self.counters["lidar_position_packets"] += 1
            case NmeaSentence():
                self.gnss.push(msg)
            case XbusMessage():
                self.imu.push(msg)
            case CameraFrame():
                self.counters["camera_frames_unused"] += 1

    def finish(self) -> None:
        self.gnss.flush()
        for window in self.lidar.flush():
            self._process(window)

    def _process(self, window: Window) -> None:
        start = time.perf_counter()
        gz = self.ground.heights(window.xyz[:, 0], window.xyz[:, 1])
        candidates = find_stems(
            window.xyz, window.sensor_xyz, gz, self.config.stems, self.rejections
        )
        self.timings["stems"] += time.perf_counter() - start
        self.counters["candidates"] += len(candidates)
        if not candidates:
            return
        start = time.perf_counter()
        pose = self.track.at(np.array([window.t_mid_ns]))
        cov = pose.cov_en[0]
        lidar = self.rig.lidar
        found: list[StemObservation] = []
        for cand in candidates:
            points = StemPoints(
                t_ns=window.t_mid_ns,
                xyz=window.xyz[cand.index],
                sensor_xyz=window.sensor_xyz[cand.index],
                ground_z=cand.ground_z,
                pose_cov_en=cov,
                pose_bias_cov_en=cov * self.config.pose.gnss_bias_fraction,
                heading_sigma_rad=float(pose.heading_sigma_rad[0]),
                range_sigma_m=lidar.effective_range_sigma_m,
                angle_sigma_rad=self.config.pose.angle_sigma_rad,
                extrinsic_sigma_xyz_m=lidar.sigma_xyz_m,
                extrinsic_sigma_rpy_rad=tuple(float(v) for v in np.radians(lidar.sigma_rpy_deg)),
                seg_uncertainty=0.0,
                detection_score=1.0,
                box_size_px=None,
                source="lidar",
                sweep=window.sweep[cand.index],
            )
            result = measure_stem(points, self.config.measure)
            if isinstance(result, Rejection):
                self.rejections[result.reason] += 1
            else:
                found.append(result)
        self.timings["measure"] += time.perf_counter() - start
        start = time.perf_counter()
        self.observations += found
        self.counters["observations"] += len(found)
        self.tree_map.update(found)
        self.timings["fusion"] += time.perf_counter() - start
