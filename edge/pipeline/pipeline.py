"""The Pipeline: the one place that wires the stages together. A RawSink, fed message by
message, the same object in a replay and in the live daemon.

LiDAR packets -> rotations -> deskewed scans (pose from GNSS/heading/IMU) -> windows -> stem
candidates -> breast-height measurement with its uncertainty budget -> per-tree fusion. NMEA and
Xbus messages feed the pose track. The step from a window's points (near the stem heights, with
their ground) and its frame's detections to the measured observations is
edge.pipeline.window_stage's ``run_window``, run here or in worker processes
(edge.pipeline.window_pool).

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
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace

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
from edge.fusion.treemap import TreeMap
from edge.measure.types import Rejection, StemObservation
from edge.perception.detection import Detector
from edge.perception.ground import GroundMap
from edge.perception.projection import CameraView
from edge.pipeline.camera import CameraIntake, DetectionRequest, load_detector
from edge.pipeline.config import EdgeConfig
from edge.pipeline.gnss import GnssIntake, ImuIntake
from edge.pipeline.lidar import LidarIntake, Window
from edge.pipeline.window_pool import WindowPool, WindowWorkerError
from edge.pipeline.window_stage import (
    WindowJob,
    WindowResult,
    WindowSettings,
    merge_parts,
    run_window,
)
from edge.pose import PoseTrack, SiteFrame
from edge.pose.time_offset import GyroLog
from edge.rig import Rig

log = logging.getLogger(__name__)


@dataclass
class _Pending:
    """A window between its job and its fusion: what this process counted for it (applied when
    it is fused, before the job's own counts), and the job's result or, with a pool, its
    Future. With a pool, a job whose camera frame is still being detected waits here
    (``job``, ``request``, ``view``) until the detections are in."""

    t_last_ns: int
    counters: Counter[str]
    result: WindowResult | None = None
    future: Future[WindowResult] | None = None
    job: WindowJob | None = None
    request: DetectionRequest | None = None
    view: CameraView | None = None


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
    ) -> None:
        """``detector``: the camera path's stem detector (default: the ONNX model that
        ``config.camera.model`` names), used when ``config.camera.enabled``.

        ``measure_workers`` > 0: each window's stem finding, association and measurement
        (``run_window``) run in that many worker processes (edge.pipeline.window_pool) while
        this one reads, decodes and deskews the next windows; results are fused in window order,
        so the map is the same as in-process (0). A window is then
        fused (``windows``, ``window_t_ns``, ``observations``, the counters) once its results
        are back: ``push`` and ``poll`` fold in what is ready, at most ``max_pending`` windows
        wait, and ``finish`` waits for all of them and stops the workers.

        ``split_windows`` (with workers): a window that comes while none is waiting is not
        queued but measured at once in parts, one in this process and one in each worker
        (``WindowJob.part``; every part finds the window's stems): about 1/(1 + workers) of the
        measurement's latency for the stem finding's CPU once more per part, the same map.
        For the live daemon, whose cores are mostly idle; a replay keeps them busy without."""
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
        self.split_windows = split_windows
        self.windows_split = 0  # windows measured in parts (``split_windows``)
        self._assembled = 0  # windows the LiDAR intake completed (fused or not)
        self._pending: deque[_Pending] = deque()
        self._sent = 0  # jobs submitted to the workers (round robin)
        lidar = rig.lidar
        self.settings = WindowSettings(
            stems=c.stems, association=c.camera.association,
            keep_lidar_in_view=c.camera.keep_lidar_in_view, measure=c.measure,
            range_sigma_m=lidar.effective_range_sigma_m, angle_sigma_rad=c.pose.angle_sigma_rad,
            extrinsic_sigma_xyz_m=lidar.sigma_xyz_m,
            extrinsic_sigma_rpy_rad=tuple(float(v) for v in np.radians(lidar.sigma_rpy_deg)),
            gnss_bias_fraction=c.pose.gnss_bias_fraction,
        )
        self._pools = [WindowPool(self.settings) for _ in range(measure_workers)]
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
                    self._send(block=False)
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
        self._send(block=False)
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
        # the earlier windows' detections first: the camera intake resolves requests in order
        for earlier in self._pending:
            self._send_one(earlier, block=True)
        pending = self._prepare(window)
        if not self._pools:
            self._run_here(pending)
            self._fuse(pending)
            return
        self._pending.append(pending)
        if self.split_windows and len(self._pending) == 1:
            self._run_split(pending)
        self._send(block=False)
        self._collect(block_above=self.max_pending)

    #: jobs in a worker's pipe or in progress at most: the others wait here, so that this
    #: process can take them itself when the workers fall behind (``_collect``)
    IN_FLIGHT_PER_WORKER = 2

    def _send(self, block: bool) -> None:
        """Submit the queued windows' jobs to the workers, in window order, while fewer than
        ``IN_FLIGHT_PER_WORKER`` per worker are in flight; a job whose frame is still being
        detected waits (``block``: for the detections) and holds back those after it."""
        in_flight = sum(p.future is not None and not p.future.done() for p in self._pending)
        for pending in self._pending:
            if pending.job is None:
                continue
            if in_flight >= self.IN_FLIGHT_PER_WORKER * len(self._pools):
                return
            if not self._send_one(pending, block):
                return
            self._sent += 1
            pending.future = self._pools[self._sent % len(self._pools)].submit(pending.job)
            pending.job = None
            in_flight += 1

    def _run_here(self, pending: _Pending) -> None:
        """Run a window's job in this process, its detections first (only the newest window's
        can be outstanding: ``_process`` resolves the others before it asks for a frame)."""
        self._send_one(pending, block=True)
        job, pending.job = pending.job, None
        assert job is not None
        pending.result = self._result_of(pending, lambda: run_window(job, self.settings))

    def _run_split(self, pending: _Pending) -> None:
        """Run a window's job in parts, the first here while the workers run the others (none
        of them has another job: nothing else is waiting), and join their results."""
        self._send_one(pending, block=True)
        job, pending.job = pending.job, None
        assert job is not None
        n = 1 + len(self._pools)
        futures = [pool.submit(replace(job, part=(k, n))) for k, pool in enumerate(self._pools, 1)]
        here = self._result_of(pending, lambda: run_window(replace(job, part=(0, n)),
                                                           self.settings))
        start = time.perf_counter()
        parts = [here, *(self._result_of(pending, f.result) for f in futures)]
        self.timings["worker_wait"] += time.perf_counter() - start
        failed = [p for p in parts if p.counters["windows_failed"]]
        pending.result = failed[0] if failed else merge_parts(parts)
        self.windows_split += 1

    def _result_of(self, pending: _Pending, result: Callable[[], WindowResult]) -> WindowResult:
        """``result()``, the window stage's result for ``pending``; where the stage raised, the
        window is logged and counted (``windows_failed``) and measures nothing, wherever it ran,
        and the run goes on. A worker that is gone (WindowWorkerError) is raised."""
        try:
            return result()
        except WindowWorkerError:
            raise
        except Exception as exc:
            log.error("window ending at %d ns: the window stage failed (%s: %s); window skipped",
                      pending.t_last_ns, type(exc).__name__, exc)
            return WindowResult(Counter(windows_failed=1), Counter(), [], None, Counter())

    def _send_one(self, pending: _Pending, block: bool) -> bool:
        """Complete the job of ``pending`` with its frame's detections (where the frame
        decoded and had a pose); False where they are not in and ``block`` is false."""
        request = pending.request
        if request is None:
            return True
        if not block and not request.done():
            return False
        pending.request = None
        frame = request.result()
        if frame is None:
            return True
        if pending.view is None:
            pending.counters["camera_frame_no_pose"] += 1
            return True
        assert pending.job is not None
        pending.job = replace(pending.job, view=pending.view, detections=frame.detections,
                              mask_scale=frame.scale)
        pending.view = None
        return True

    def _collect(self, block_above: int | None) -> int:
        """Fuse finished windows from the front of the queue; with ``block_above``, wait for
        the oldest while more than that many are queued. Returns the windows fused."""
        done = 0
        while self._pending:
            head = self._pending[0]
            must = block_above is not None and len(self._pending) > block_above
            if head.result is None and (head.future is None or not head.future.done()):
                if not must:
                    break
                # rather than wait for the workers, take the newest job not sent yet (the
                # workers go on with theirs; the results are the same wherever a job runs)
                unsent = [p for p in self._pending if p.job is not None]
                if unsent:
                    self._run_here(unsent[-1])
                    self._send(block=False)
                    continue
            if head.future is not None:
                start = time.perf_counter()
                head.result = self._result_of(head, head.future.result)
                self.timings["worker_wait"] += time.perf_counter() - start
                head.future = None
            self._pending.popleft()
            self._fuse(head)
            done += 1
        return done

    def _prepare(self, window: Window) -> _Pending:
        """A window's job for ``run_window``: its points near the stem heights with their ground
        (from this process's ground map), the pose at its mid time and, where it has a camera
        frame, the camera's view at the frame (its detections are added when they are in:
        ``_send_one``). What this process counts for the window goes into the pending entry,
        applied when it is fused."""
        counters: Counter[str] = Counter()
        if self._msg_counters is not self.counters:
            counters.update(self._msg_counters)
            self._msg_counters.clear()
        # the window's frame is decoded and detected on the detector thread meanwhile
        request = self.camera.request(window.t_mid_ns) if self.camera is not None else None
        start = time.perf_counter()
        # the finder and the association never look at the other points (ground, crowns,
        # points over unknown ground): a subset in the same order gives the same candidates
        keep, gz = self.ground.heights_in_span(window.xyz, *self.settings.height_span_m())
        pose = self.track.at(np.array([window.t_mid_ns]))
        job = WindowJob(window.t_mid_ns, window.xyz[keep], window.sensor_xyz[keep],
                        window.sweep[keep], gz, pose.cov_en[0], float(pose.heading_sigma_rad[0]))
        # the view from the pose track as it is now (the frame's time and calibration are
        # known before its detections)
        view = None
        if request is not None and (shot := request.shot()) is not None:
            view = self._camera_view(*shot)
        self.timings["prepare"] += time.perf_counter() - start
        return _Pending(window.t_last_ns, counters, job=job, request=request, view=view)

    def _fuse(self, pending: _Pending) -> None:
        """One window into the map: its counts, its rejections and its observations."""
        self.windows += 1
        self.window_t_ns = pending.t_last_ns
        done = pending.result
        assert done is not None
        self.counters.update(pending.counters)
        self.counters.update(done.counters)
        self.rejections.update(done.rejections)
        self.timings.update(done.seconds)
        if done.bias_cov is None:
            return
        found: list[StemObservation] = []
        for result in done.results:
            if isinstance(result, Rejection):
                self.rejections[result.reason] += 1
            else:
                found.append(result)
        start = time.perf_counter()
        self.observations += found
        self.counters["observations"] += len(found)
        self.tree_map.update(found, done.bias_cov)
        self.timings["fusion"] += time.perf_counter() - start

    def _camera_view(self, t_ns: int, calibration: CameraCalibration | None
                     ) -> CameraView | None:
        """The camera's pose in the site frame at a frame's exposure middle ``t_ns``; None where
        the pose track does not cover it (counted as ``camera_frame_no_pose`` where the frame
        decodes)."""
        pose = self.track.at(np.array([t_ns]))
        if not pose.valid[0]:
            return None
        cam = self.rig.camera
        assert cam is not None  # checked when the camera path was built
        return CameraView.from_poses(
            t_ns, pose.R_site_base[0], pose.p_site_base[0], cam.rotation(),
            np.asarray(cam.xyz, float), calibration or cam.calibration(),
        )
