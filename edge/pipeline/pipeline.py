"""The Pipeline: the one place that wires the stages together. A RawSink, fed message by
message, the same object in a replay and in the live daemon.

LiDAR packets -> rotations -> deskewed scans (pose from GNSS/heading/IMU) -> windows -> stem
candidates -> breast-height measurement with its uncertainty budget -> per-tree fusion. NMEA and
Xbus messages feed the pose track. The step from a window's points (near the stem heights, with
their ground) and its frame's detections to the measured observations is
edge.pipeline.window_stage's ``run_window``, run here or in worker processes
(edge.pipeline.window_queue).

Stem candidates: with the camera path on, a window with a
frame within ``camera.max_frame_age_s`` of its mid time takes the stems its detections select
(LiDAR-camera association) and the LiDAR-only finder's stems that no detection covers (outside
the camera's view; inside it too unless ``camera.keep_lidar_in_view`` is false); a window
without one uses the LiDAR-only finder alone (counted: windows_camera, windows_lidar_only,
candidates_camera, candidates_lidar). With the camera path off, camera frames are only counted.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

from drivers.messages import (
    VELODYNE_DATA_PORT,
    CameraCalibration,
    CameraFrame,
    LidarPacket,
    NmeaSentence,
    RawMessage,
    XbusMessage,
)
from edge.errors import InputError
from edge.fusion.heading_check import heading_of, heading_report
from edge.fusion.treemap import TreeMap
from edge.measure.types import Rejection, StemObservation
from edge.perception.detection import Detector
from edge.perception.ground import GroundMap
from edge.perception.projection import CameraView
from edge.pipeline.camera import CameraIntake, FrameDetector
from edge.pipeline.config import EdgeConfig
from edge.pipeline.gnss import GnssIntake, ImuIntake
from edge.pipeline.lidar import LidarIntake, Window
from edge.pipeline.lidar_noise import LidarNoise
from edge.pipeline.window_queue import PendingWindow, WindowQueue
from edge.pipeline.window_stage import WindowJob, WindowSettings
from edge.pose import PoseTrack, SiteFrame
from edge.pose.time_offset import GyroLog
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
        detector: Detector | None = None,
        measure_workers: int = 0,
        max_pending: int = 4,
        split_windows: bool = False,
        detect_here: bool = True,
    ) -> None:
        """``detector``: the camera path's stem detector (default: the ONNX model that
        ``config.camera.model`` names), used when ``config.camera.enabled``.

        ``measure_workers`` > 0: each window's stem finding, association and measurement
        (``run_window``) run in that many worker processes while this one reads, decodes and
        deskews the next windows (``window_queue``, edge.pipeline.window_queue: at most
        ``max_pending`` windows wait; ``split_windows`` runs a window that finds the workers idle
        in parts, here and in each worker, for the live daemon's latency). Results are fused in
        window order, so the map is the same as in-process (0); a window is then fused
        (``windows``, ``window_t_ns``, ``observations``, the counters) once its results are
        back: ``push`` and ``poll`` fold in what is ready, ``finish`` waits for all of them and
        stops the workers.

        ``detect_here`` False (with workers): the camera frames are detected in the workers
        only, a split window's too, and this process opens no detector of its own (the
        daemon: one onnxruntime session in memory, not two); it then takes over only windows
        without a frame when the workers fall behind. True: this process detects the frames of
        the windows it runs itself. With ``detect_here`` False and ``split_windows``, a
        window's frame goes to the worker for detection as soon as it is known, ahead of the
        window's completion (``_detect_early``), so that the window's latency does not wait
        for the detector."""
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
        self.tree_map.heading_sigma_deg = None if rig.gnss is None else rig.gnss.heading_sigma_deg
        self.counters: Counter[str] = Counter()
        self.rejections: Counter[str] = Counter()
        self.observations: list[StemObservation] = []
        self.timings: Counter[str] = Counter()
        #: measurement windows completed, the last one's end (int64 ns), and how many windows a
        #: restored map already holds (passed over: see edge.pipeline.checkpoint)
        self.windows = 0
        self.window_t_ns: int | None = None
        self.resume_windows = 0
        self._assembled = 0  # windows the LiDAR intake completed (fused or not)
        lidar = rig.lidar
        #: the range sigma each window is measured with (the rig's, or the one the fits read)
        self.lidar_noise = LidarNoise(lidar.effective_range_sigma_m, c.lidar.range_sigma_from_fits)
        self.camera: CameraIntake | None = None
        frame_detector = None
        if c.camera.enabled:
            if rig.camera is None:
                raise InputError(
                    "camera path on, but the rig has no [camera] section (its mount and "
                    "intrinsics); add one to rig.toml or use --camera off"
                )
            self.camera = CameraIntake(c.camera)
            frame_detector = FrameDetector(c.camera, detector,
                                           (rig.camera.width, rig.camera.height))
            detect_here = detect_here or not measure_workers
            if detect_here:
                frame_detector.prepare()  # before a worker is forked, which then has it too
        self.settings = WindowSettings(
            stems=c.stems, association=c.camera.association,
            keep_lidar_in_view=c.camera.keep_lidar_in_view, measure=c.measure,
            range_sigma_m=lidar.effective_range_sigma_m, angle_sigma_rad=c.pose.angle_sigma_rad,
            extrinsic_sigma_xyz_m=lidar.sigma_xyz_m,
            extrinsic_sigma_rpy_rad=tuple(float(v) for v in np.radians(lidar.sigma_rpy_deg)),
            gnss_bias_fraction=c.pose.gnss_bias_fraction, camera=frame_detector,
        )
        #: frames are sent for detection ahead of their windows (see _detect_early); the key
        #: of the window whose frame was sent (LidarIntake.expected_window)
        self._early = self.camera is not None and not detect_here and split_windows
        self._early_window: int | None = None
        self.window_queue = WindowQueue(self.settings, measure_workers, max_pending=max_pending,
                                        split=split_windows, detect_here=detect_here,
                                        fuse=self._fuse,
                                        timings=self.timings)
        #: with workers, message counts wait for the next window (so a checkpoint's counters
        #: are those at that window's assembly, as without them)
        self._msg_counters: Counter[str] = Counter() if measure_workers else self.counters

    @property
    def site(self) -> SiteFrame | None:
        return self.gnss.site

    def push(self, msg: RawMessage) -> None:
        match msg:
            case LidarPacket(port=port) if port == VELODYNE_DATA_PORT:
                start = time.perf_counter()
                scans = self.lidar.counters["scans"]
                windows = self.lidar.push(msg)
                self.timings["lidar"] += time.perf_counter() - start
                for window in windows:
                    self._process(window)
                if self._early and self.lidar.counters["scans"] != scans:
                    self._detect_early()  # the next window's expected mid time moved
                if len(self.window_queue):
                    self.window_queue.poll()
            case LidarPacket():
                self._msg_counters["lidar_position_packets"] += 1
            case NmeaSentence():
                self.gnss.push(msg)
            case XbusMessage():
                if (data := self.imu.push(msg)) is not None:
                    self.gyro.add(msg.sensor_ns, data)
            case CameraFrame() if self.camera is not None:
                self.camera.push(msg)
                if self._early:
                    self._detect_early()
            case CameraFrame():
                self._msg_counters["camera_frames_unused"] += 1

    def finish(self) -> None:
        self.gnss.flush()
        for window in self.lidar.flush():
            self._process(window)
        self.window_queue.drain()
        if self._msg_counters is not self.counters:
            self.counters.update(self._msg_counters)
            self._msg_counters.clear()
        self.close()
        if self.camera is not None:
            self.camera.finish()

    def take_observations(self) -> list[StemObservation]:
        """The observations fused since the last take (all of them until one), in fusion
        order; the pipeline keeps none of them afterwards."""
        taken, self.observations = self.observations, []
        return taken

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

    def heading_report(self) -> dict[str, object]:
        """report.json's ``heading_check``: the heading bias the reported trees show (see
        edge.fusion.heading_check), against the rig's heading sigma and offset."""
        gnss, reported = self.rig.gnss, self.tree_map.reported()
        return heading_report(heading_of(reported),
                              None if gnss is None else gnss.heading_sigma_deg,
                              0.0 if gnss is None else gnss.heading_offset_deg,
                              self.tree_map.heading_correction(reported) is not None)

    def resume(self, tree_map: TreeMap, windows: int,
               lidar_noise: dict[str, Any] | None = None) -> None:
        """Continue from a checkpoint: ``tree_map`` holds the first ``windows`` windows, which a
        replay from the start passes over (neither measured nor fused again); the live
        daemon's restored map passes over none. The map takes the rig's heading sigma;
        ``lidar_noise``: the checkpoint's LidarNoise.state (None: none was kept; the daemon's
        windows are counted anew, ``windows`` 0: a sigma read applies from the first)."""
        tree_map.heading_sigma_deg = self.tree_map.heading_sigma_deg
        self.tree_map = tree_map
        self.resume_windows = windows
        if lidar_noise is not None:
            self.lidar_noise.restore(lidar_noise, renumbered=windows == 0)

    def poll(self) -> int:
        """Fold the measurement results that are ready into the map, in window order (with a
        measurement pool; a no-op without); returns the windows folded. ``push`` polls too."""
        return self.window_queue.poll()

    def close(self) -> None:
        """Stop the measurement workers (``finish`` does; idempotent). Results not yet folded
        are dropped."""
        self.window_queue.close()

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
        if self.lidar_noise.reading:  # the windows before the reading could change are fused
            self.window_queue.settle(LidarNoise.LAG_WINDOWS)
        self.window_queue.add(self._prepare(window))

    def _prepare(self, window: Window) -> PendingWindow:
        """A window's job for ``run_window``: its points near the stem heights with their ground
        (from this process's ground map), the pose at its mid time and, where it has a camera
        frame with a pose, the frame (detected where the job runs) and the camera's view at
        it. What this process counts for the window goes into the pending entry, applied when
        it is fused."""
        counters: Counter[str] = Counter()
        if self._msg_counters is not self.counters:
            counters.update(self._msg_counters)
            self._msg_counters.clear()
        start = time.perf_counter()
        # the finder and the association never look at the other points (ground, crowns,
        # points over unknown ground): a subset in the same order gives the same candidates
        keep, gz = self.ground.heights_in_span(window.xyz, *self.settings.height_span_m())
        pose = self.track.at(np.array([window.t_mid_ns]))
        job = WindowJob(window.t_mid_ns, window.xyz[keep], window.sensor_xyz[keep],
                        window.sweep[keep], gz, pose.cov_en[0], float(pose.heading_sigma_rad[0]),
                        pose_jitter_m=window.pose_jitter_m,
                        range_sigma_m=self.lidar_noise.sigma_for(self._assembled))
        frame = self.camera.frame_for(window.t_mid_ns) if self.camera is not None else None
        if frame is not None:
            view = self._camera_view(frame.sensor_ns, frame.calibration)
            if view is None:
                counters["camera_frame_no_pose"] += 1
            else:
                job = replace(job, view=view, frame=frame)
        self.timings["prepare"] += time.perf_counter() - start
        return PendingWindow(window.t_last_ns, counters, job=job,
                             antenna_en=self.track.antenna_of(pose)[0, :2])

    #: how much (ns) a camera frame's spacing may vary, for _detect_early
    FRAME_JITTER_NS = 5_000_000

    def _detect_early(self) -> None:
        """Send the frame of the window to complete next for detection once it is known (called
        when a scan is formed and when a frame comes, the only times that can change it): the
        frame nearest the window's expected mid time (``LidarIntake.expected_window``), as
        ``CameraIntake.frame_for`` will choose it at the window's end, once no later frame can
        be nearer (one past the mid time has come, or the next one, a frame period after the
        newest, would be farther by more than ``FRAME_JITTER_NS``). Where the window ends
        otherwise (cut short, or its mid time nearer another frame), the detection goes unused
        and the window's own is made at its end: the results are the same either way."""
        assert self.camera is not None
        expected = self.lidar.expected_window()
        if expected is None or expected[0] == self._early_window:
            return
        t_mid, newest, period = expected[1], self.camera.newest_ns, self.camera.period_ns
        if newest is None or (frame := self.camera.peek(t_mid)) is None:
            return
        if newest < t_mid and (period is None or newest + period - t_mid
                               <= abs(frame.sensor_ns - t_mid) + self.FRAME_JITTER_NS):
            return
        self._early_window = expected[0]
        self.window_queue.detect_early(frame)

    def _fuse(self, pending: PendingWindow) -> None:
        """One window into the map: its counts, its rejections and its observations."""
        self.windows += 1
        self.window_t_ns = pending.t_last_ns
        done = pending.result
        assert done is not None
        self.counters.update(pending.counters)
        self.counters.update(done.counters)
        self.rejections.update(done.rejections)
        self.timings.update(done.seconds)
        if self.camera is not None:
            self.camera.counters.update(done.camera)
        if done.bias_cov is None:
            return
        found: list[StemObservation] = []
        for result in done.results:
            if isinstance(result, Rejection):
                self.rejections[result.reason] += 1
            else:
                found.append(result)
        self.lidar_noise.add(found, self.windows)
        start = time.perf_counter()
        self.observations += found
        self.counters["observations"] += len(found)
        self.tree_map.update(found, done.bias_cov, pending.antenna_en)
        self.timings["fusion"] += time.perf_counter() - start

    def _camera_view(self, t_ns: int, calibration: CameraCalibration | None
                     ) -> CameraView | None:
        """The camera's pose in the site frame at a frame's exposure middle ``t_ns``; None where
        the pose track does not cover it (the frame is then not detected: counted as
        ``camera_frame_no_pose``)."""
        pose = self.track.at(np.array([t_ns]))
        if not pose.valid[0]:
            return None
        cam = self.rig.camera
        assert cam is not None  # checked when the camera path was built
        return CameraView.from_poses(
            t_ns, pose.R_site_base[0], pose.p_site_base[0], cam.rotation(),
            np.asarray(cam.xyz, float), calibration or cam.calibration(),
        )
