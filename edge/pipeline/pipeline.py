"""The Pipeline: the one place that wires the stages together. A RawSink, fed message by
message, the same object in a replay and in the live daemon.

LiDAR packets -> rotations -> deskewed scans (pose from GNSS/heading/IMU) -> windows -> stem
candidates -> breast-height measurement with its uncertainty budget -> per-tree fusion. NMEA and
Xbus messages feed the pose track. Stem candidates: with the camera path on, a window with a
frame within ``camera.max_frame_age_s`` of its mid time takes the stems its detections select
(LiDAR-camera association) and the LiDAR-only finder's stems that no detection covers (outside
the camera's view; inside it too unless ``camera.keep_lidar_in_view`` is false); a window
without one uses the LiDAR-only finder alone (counted: windows_camera, windows_lidar_only,
candidates_camera, candidates_lidar). With the camera path off, camera frames are only counted.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from drivers.messages import (
    VELODYNE_DATA_PORT,
    CameraFrame,
    LidarPacket,
    NmeaSentence,
    RawMessage,
    XbusMessage,
)
from edge.errors import InputError
from edge.fusion.treemap import TreeMap
from edge.measure.stem import measure_stem
from edge.measure.types import Rejection, StemObservation, StemPoints
from edge.perception.association import CameraCandidate, CameraView, associate
from edge.perception.camera_merge import lidar_outside_camera
from edge.perception.detection import Detector
from edge.perception.ground import GroundMap
from edge.perception.lidar_stems import find_stems
from edge.pipeline.camera import CameraIntake, FrameDetections, load_detector
from edge.pipeline.config import EdgeConfig
from edge.pipeline.gnss import GnssIntake, ImuIntake
from edge.pipeline.lidar import LidarIntake, Window
from edge.pipeline.measure_pool import MeasurePool, Result
from edge.pose import PoseTrack, SiteFrame
from edge.pose.time_offset import GyroLog
from edge.rig import Rig

log = logging.getLogger(__name__)


@dataclass
class _Pending:
    """A window between its stem candidates and its fusion: the measurement's inputs (or the
    Future of its results, with a pool) and what the window counts, applied when it is fused."""

    t_last_ns: int
    counters: Counter[str]
    rejections: Counter[str]
    points: list[StemPoints] = field(default_factory=list)
    bias_cov: np.ndarray | None = None  # None: no candidates (nothing to measure or fuse)
    future: Future[tuple[list[Result], float]] | None = None
    results: list[Result] = field(default_factory=list)


class Pipeline:
    """Raw messages in (``push``), trees out (``tree_map``); ``finish`` flushes what is held."""

    def __init__(
        self,
        rig: Rig,
        config: EdgeConfig | None = None,
        *,
        site_origin: tuple[float, float, float] | None = None,
        detector: Detector | None = None,
        measure_workers: int = 0,
        max_pending: int = 4,
    ) -> None:
        """``detector``: the camera path's stem detector (default: the ONNX model that
        ``config.camera.model`` names), used when ``config.camera.enabled``.

        ``measure_workers`` > 0: breast-height measurement runs in that many worker processes
        (edge.pipeline.measure_pool) while this one assembles the next windows; results are
        fused in window order, so the map is the same as in-process (0). A window is then
        fused (``windows``, ``window_t_ns``, ``observations``, the counters) once its results
        are back: ``push`` and ``poll`` fold in what is ready, at most ``max_pending`` windows
        wait, and ``finish`` waits for all of them and stops the workers."""
        self.rig = rig
        self.config = config or EdgeConfig()
        c = self.config
        self.track = PoseTrack(rig.gnss, rig.imu)
        self.ground = GroundMap(c.ground)
        self.gnss = GnssIntake(self.track, site_origin)
        self.imu = ImuIntake(self.track)
        self.gyro = GyroLog()  # yaw rates for the GNSS-IMU time alignment check
        self.lidar = LidarIntake(rig.lidar, self.track, self.ground, c.lidar)
        self.tree_map = TreeMap(c.fusion)
        self.counters: Counter[str] = Counter()
        self.rejections: Counter[str] = Counter()
        self.observations: list[StemObservation] = []
        self.timings: Counter[str] = Counter()
        #: measurement windows completed, the last one's end (int64 ns), and how many windows a
        #: restored map already holds (passed over: see edge.pipeline.checkpoint)
        self.windows = 0
        self.window_t_ns: int | None = None
        self.resume_windows = 0
        self.max_pending = max_pending
        self._assembled = 0  # windows the LiDAR intake completed (fused or not)
        self._pending: deque[_Pending] = deque()
        self._pools = [MeasurePool(c.measure) for _ in range(measure_workers)]
        #: with a pool, message counts wait for the next window (so a checkpoint's counters are
        #: those at that window's assembly, as without one)
        self._msg_counters: Counter[str] = Counter() if self._pools else self.counters
        self.camera: CameraIntake | None = None
        if c.camera.enabled:
            if rig.camera is None:
                raise InputError(
                    "camera path on, but the rig has no [camera] section (its mount and "
                    "intrinsics); add one to rig.toml or use --camera off"
                )
            self.camera = CameraIntake(
                c.camera,
                detector or load_detector(c.camera),
                (rig.camera.width, rig.camera.height),
            )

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
                if self._pending:
                    self._collect(block_above=None)
            case LidarPacket():
                self._msg_counters["lidar_position_packets"] += 1
            case NmeaSentence():
                self.gnss.push(msg)
            case XbusMessage():
                if (data := self.imu.push(msg)) is not None:
                    self.gyro.add(msg.sensor_ns, data)
            case CameraFrame() if self.camera is not None:
                self.camera.push(msg)
            case CameraFrame():
                self._msg_counters["camera_frames_unused"] += 1

    def finish(self) -> None:
        self.gnss.flush()
        for window in self.lidar.flush():
            self._process(window)
        self._collect(block_above=0)
        if self._msg_counters is not self.counters:
            self.counters.update(self._msg_counters)
            self._msg_counters.clear()
        self.close()
        if self.camera is not None:
            self.camera.finish()
            self.timings.update(self.camera.timings)  # camera_decode, camera_detect (s)

    def counter_report(self) -> dict[str, object]:
        """Every stage's counters, sorted by name: report.json's ``pipeline`` section (the same in
        a replay and in the live daemon)."""
        return {
            "counters": dict(sorted(self.counters.items())),
            "lidar": dict(sorted(self.lidar.counters.items())),
            "decoder": self.lidar.decoder.counters.as_dict(),
            "gnss": dict(sorted(self.gnss.counters.items())),
            "gnss_sigma_sources": dict(sorted(self.gnss.sigma_sources.items())),
            "gnss_fix_qualities": dict(sorted(self.gnss.fix_qualities.items())),
            "imu": dict(sorted(self.imu.counters.items())),
            "camera": dict(sorted(self.camera.counters.items())) if self.camera else None,
        }

    def resume(self, tree_map: TreeMap, windows: int) -> None:
        """Continue from a checkpoint: ``tree_map`` holds the first ``windows`` windows, which a
        replay from the start passes over (neither measured nor fused again)."""
        self.tree_map = tree_map
        self.resume_windows = windows

    def poll(self) -> int:
        """Fold the measurement results that are ready into the map, in window order (with a
        measurement pool; a no-op without); returns the windows folded. ``push`` polls too."""
        return self._collect(block_above=None)

    def close(self) -> None:
        """Stop the measurement workers and the detector thread (``finish`` does; idempotent).
        Results not yet folded are dropped."""
        if self.camera is not None:
            self.camera.close()
        for pool in self._pools:
            pool.close()
        self._pools = []
        self._pending.clear()

    def _process(self, window: Window) -> None:
        self._assembled += 1
        if self._assembled <= self.resume_windows:
            # fused before the restart: in the restored map (edge.pipeline.checkpoint)
            if self._msg_counters is not self.counters:
                self.counters.update(self._msg_counters)
                self._msg_counters.clear()
            self.windows += 1
            self.window_t_ns = window.t_last_ns
            return
        pending = self._prepare(window)
        if not self._pools:
            if pending.points:
                start = time.perf_counter()
                pending.results = [measure_stem(p, self.config.measure) for p in pending.points]
                self.timings["measure"] += time.perf_counter() - start
            self._fuse(pending)
            return
        if pending.points:
            pending.future = self._pools[self._assembled % len(self._pools)].submit(pending.points)
        pending.points = []
        self._pending.append(pending)
        self._collect(block_above=self.max_pending)

    def _collect(self, block_above: int | None) -> int:
        """Fuse finished windows from the front of the queue; with ``block_above``, wait for
        the oldest while more than that many are queued. Returns the windows fused."""
        done = 0
        while self._pending:
            head = self._pending[0]
            if head.future is not None:
                must = block_above is not None and len(self._pending) > block_above
                if not must and not head.future.done():
                    break
                start = time.perf_counter()
                head.results, seconds = head.future.result()
                self.timings["measure_wait"] += time.perf_counter() - start
                self.timings["measure"] += seconds
                head.future = None
            self._pending.popleft()
            self._fuse(head)
            done += 1
        return done

    def _prepare(self, window: Window) -> _Pending:
        """A window's stem candidates (LiDAR finder, camera association) as the measurement's
        inputs. What the window counts goes into the pending entry, applied when it is fused."""
        counters: Counter[str] = Counter()
        rejections: Counter[str] = Counter()
        if self._msg_counters is not self.counters:
            counters.update(self._msg_counters)
            self._msg_counters.clear()
        pending = _Pending(window.t_last_ns, counters, rejections)
        # the window's frame is decoded and detected on the detector thread meanwhile
        request = self.camera.request(window.t_mid_ns) if self.camera is not None else None
        start = time.perf_counter()
        gz = self.ground.heights(window.xyz[:, 0], window.xyz[:, 1])
        candidates = find_stems(window.xyz, window.sensor_xyz, gz, self.config.stems, rejections)
        self.timings["stems"] += time.perf_counter() - start
        image: list[CameraCandidate] = []
        frame = request.result() if request is not None else None
        view = self._camera_view(frame, counters) if frame is not None else None
        if view is not None:
            start = time.perf_counter()
            a = self.config.camera.association
            image = associate(window.xyz, window.sensor_xyz, gz, view, frame.detections, a,
                              rejections, mask_scale=frame.scale, lidar_stems=candidates,
                              stem_config=self.config.stems)
            candidates = lidar_outside_camera(
                view, image, candidates, a,
                keep_in_view=self.config.camera.keep_lidar_in_view, counters=counters,
            )
            self.timings["association"] += time.perf_counter() - start
            counters["windows_camera"] += 1
        else:
            counters["windows_lidar_only"] += 1
        counters["candidates"] += len(candidates) + len(image)
        counters["candidates_lidar"] += len(candidates)
        counters["candidates_camera"] += len(image)
        if not candidates and not image:
            return pending
        pose = self.track.at(np.array([window.t_mid_ns]))
        cov = pose.cov_en[0]
        pending.bias_cov = cov * self.config.pose.gnss_bias_fraction
        lidar = self.rig.lidar
        rpy_sigma = tuple(float(v) for v in np.radians(lidar.sigma_rpy_deg))
        for cand in [*candidates, *image]:
            from_camera = isinstance(cand, CameraCandidate)
            pending.points.append(StemPoints(
                t_ns=window.t_mid_ns,
                xyz=window.xyz[cand.index],
                sensor_xyz=window.sensor_xyz[cand.index],
                ground_z=cand.ground_z,
                pose_cov_en=cov,
                pose_bias_cov_en=pending.bias_cov,
                heading_sigma_rad=float(pose.heading_sigma_rad[0]),
                range_sigma_m=lidar.effective_range_sigma_m,
                angle_sigma_rad=self.config.pose.angle_sigma_rad,
                extrinsic_sigma_xyz_m=lidar.sigma_xyz_m,
                extrinsic_sigma_rpy_rad=rpy_sigma,
                seg_uncertainty=cand.seg_uncertainty if from_camera else 0.0,
                detection_score=cand.detection_score if from_camera else 1.0,
                box_size_px=cand.box_size_px if from_camera else None,
                source="camera" if from_camera else "lidar",
                sweep=window.sweep[cand.index],
            ))
        return pending

    def _fuse(self, pending: _Pending) -> None:
        """One window into the map: its counts, its measurements' rejections and observations."""
        self.windows += 1
        self.window_t_ns = pending.t_last_ns
        self.counters.update(pending.counters)
        self.rejections.update(pending.rejections)
        if pending.bias_cov is None:
            return
        found: list[StemObservation] = []
        for result in pending.results:
            if isinstance(result, Rejection):
                self.rejections[result.reason] += 1
            else:
                found.append(result)
        start = time.perf_counter()
        self.observations += found
        self.counters["observations"] += len(found)
        self.tree_map.update(found, pending.bias_cov)
        self.timings["fusion"] += time.perf_counter() - start

    def _camera_view(
        self, frame: FrameDetections, counters: Counter[str]
    ) -> CameraView | None:
        """The camera's pose in the site frame at the frame's exposure middle; None (counted as
        ``camera_frame_no_pose``) where the pose track does not cover it."""
        pose = self.track.at(np.array([frame.t_ns]))
        if not pose.valid[0]:
            counters["camera_frame_no_pose"] += 1
            return None
        cam = self.rig.camera
        assert cam is not None  # checked when the camera path was built
        return CameraView.from_poses(
            frame.t_ns, pose.R_site_base[0], pose.p_site_base[0], cam.rotation(),
            np.asarray(cam.xyz, float), frame.calibration or cam.calibration(),
        )
