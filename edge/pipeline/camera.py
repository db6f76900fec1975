"""The camera intake: holds the encoded frames as they arrive and, for each LiDAR window, decodes
and runs the stem detector on the one frame nearest the window's mid time (within
``max_frame_age_s``); every other frame is dropped undecoded, so a 10 fps camera costs about two
decodes and detections per second at the default five-sweep windows. The decoding and detection
run on the intake's detector thread (``request``) while the pipeline finds the window's LiDAR
stems: on a 2-core box that keeps them off the LiDAR path's critical path.

Frames are JPEG or PNG (``CameraFrame.format``); JPEG is decoded at 1/``decode_scale`` of its
size straight from the DCT (OpenCV's reduced modes), as the detector letterboxes to its input
size anyway; boxes come back in pixels of the original image. Undecodable frames are counted
(``frames_undecodable``) and skipped.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from drivers.messages import CameraCalibration, CameraFrame
from edge.errors import ConfigError, InputError
from edge.perception.association import AssociationConfig
from edge.perception.detection import Detection, Detector

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = "models/stem_detector_int8.onnx"
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


@dataclass(frozen=True)
class CameraPathConfig:
    """The ``[camera]`` config section.

    enabled: use camera detections to select stem points (``edge replay --camera on`` sets it).
    model: the ONNX detector; a relative path is looked up in the working directory, then in
        the repository/package root (where ``models/`` lives).
    threads: onnxruntime intra-op threads. score_threshold: detections below it are ignored.
    max_frame_age_s: the frame used for a window is at most this far (s) from its mid time;
        without one the window falls back to the LiDAR-only finder.
    decode_scale: JPEG frames are decoded at 1/scale (1, 2, 4 or 8) of their size; 0 (auto):
        the largest reduction that still gives the detector its full input resolution (from its
        ``layout.input_hw`` where it has one, else 1).
    keep_lidar_in_view: in a window with a frame, also keep LiDAR-only stems inside the camera's
        view that no detection selected (True: union; False: the camera decides in its view).
    buffer_s: how long (s) encoded frames are held waiting for their window.
    """

    enabled: bool = False
    model: str = DEFAULT_MODEL
    threads: int = 1
    score_threshold: float = 0.25
    max_frame_age_s: float = 0.1
    decode_scale: int = 0
    keep_lidar_in_view: bool = True
    buffer_s: float = 5.0
    association: AssociationConfig = field(default_factory=AssociationConfig)

    def __post_init__(self) -> None:
        if self.decode_scale not in (0, *_REDUCED):
            raise ConfigError(
                f"camera.decode_scale = {self.decode_scale}: must be 0 (auto), 1, 2, 4 or 8"
            )
        if self.threads < 1:
            raise ConfigError(f"camera.threads = {self.threads}: must be >= 1")
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ConfigError(f"camera.score_threshold = {self.score_threshold}: must be in [0, 1]")
        if self.max_frame_age_s < 0 or self.buffer_s <= 0:
            raise ConfigError("camera.max_frame_age_s must be >= 0 and camera.buffer_s > 0")


def resolve_model(model: str) -> Path:
    """The detector file: absolute as given; relative in the working directory, else under the
    repository root. InputError naming both places when neither has it."""
    path = Path(model).expanduser()
    candidates = [path] if path.is_absolute() else [Path.cwd() / path, REPO_ROOT / path]
    for p in candidates:
        if p.is_file():
            return p
    raise InputError(
        f"camera.model: {model} not found (looked in {', '.join(str(p) for p in candidates)}); "
        "set camera.model in the config or use --camera off"
    )


def load_detector(config: CameraPathConfig) -> Detector:
    """The ONNX stem detector of ``config`` (edge.perception.detector.OnnxDetector), one
    intra-op thread pool of ``threads`` threads, keeping scores from ``score_threshold``."""
    from edge.perception.detector import DetectorConfig, OnnxDetector

    return OnnxDetector(
        resolve_model(config.model),
        DetectorConfig(score_threshold=config.score_threshold, intra_threads=config.threads),
    )


@dataclass(frozen=True)
class FrameDetections:
    """The detections of one decoded frame. ``scale``: the frame was decoded at 1/scale, so masks
    are at 1/scale of the original resolution (boxes are already in original pixels)."""

    t_ns: int
    calibration: CameraCalibration | None
    detections: list[Detection]
    scale: int


def decode_frame(frame: CameraFrame, scale: int) -> np.ndarray | None:
    """The frame's image as BGR uint8, JPEG at 1/scale of its size; None when undecodable."""
    buf = np.frombuffer(frame.data, np.uint8)
    if buf.size == 0:
        return None
    flag = _REDUCED[scale] if frame.format == "jpeg" else cv2.IMREAD_COLOR
    try:
        image = cv2.imdecode(buf, flag)
    except cv2.error:
        return None
    return image


class CameraIntake:
    """Camera frames in (``push``), the detections of the frame for a window out
    (``detections_for``)."""

    def __init__(
        self,
        config: CameraPathConfig,
        detector: Detector,
        image_size: tuple[int, int] | None = None,
    ) -> None:
        """``image_size``: (width, height) px of frames that carry no calibration (the rig's)."""
        self.config = config
        self.detector = detector
        self.image_size = image_size
        self.counters: Counter[str] = Counter()
        self.timings: Counter[str] = Counter()
        self._frames: deque[CameraFrame] = deque()
        self._cache: FrameDetections | None = None
        self._executor: ThreadPoolExecutor | None = None  # the detector thread, on first use

    def push(self, frame: CameraFrame) -> None:
        self.counters["frames"] += 1
        if self._frames and frame.sensor_ns <= self._frames[-1].sensor_ns:
            self.counters["frames_out_of_order"] += 1
            return
        self._frames.append(frame)
        horizon = frame.sensor_ns - int(self.config.buffer_s * 1e9)
        while self._frames and self._frames[0].sensor_ns < horizon:
            self._frames.popleft()
            self.counters["frames_expired"] += 1

    def detections_for(self, t_ns: int) -> FrameDetections | None:
        """The detections of the frame nearest ``t_ns`` (int64 ns) within ``max_frame_age_s``,
        decoding and detecting it once; None when there is no such frame (or it is
        undecodable). Frames older than the chosen one are released."""
        return self.request(t_ns).result()

    def request(self, t_ns: int) -> DetectionRequest:
        """``detections_for`` in two steps: the frame is chosen (and older ones released) now,
        its decoding and detection start on the intake's detector thread, and the request's
        ``result()`` waits for them (onnxruntime and OpenCV's decoder release the GIL, so the
        caller's own work on the LiDAR window runs meanwhile). The outcome is the same as
        ``detections_for``'s; requests must be resolved in the order they were made."""
        max_age = int(self.config.max_frame_age_s * 1e9)
        frame = self._nearest(t_ns)
        cached = self._cache
        if (
            cached is not None
            and abs(cached.t_ns - t_ns) <= max_age
            and (frame is None or abs(cached.t_ns - t_ns) <= abs(frame.sensor_ns - t_ns))
        ):
            return DetectionRequest(self, None, None, cached)
        if frame is None or abs(frame.sensor_ns - t_ns) > max_age:
            self.counters["windows_without_frame"] += 1
            return DetectionRequest(self, None, None, None)
        while self._frames and self._frames[0].sensor_ns < frame.sensor_ns:
            self._frames.popleft()
            self.counters["frames_skipped"] += 1
        self._frames.popleft()
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="detector")
        scale = self._scale(frame)
        return DetectionRequest(self, frame, self._executor.submit(self._run, frame, scale), None)

    def _run(self, frame: CameraFrame, scale: int) -> tuple[list[Detection] | None, int, float,
                                                             float]:
        """On the detector thread: (detections or None when undecodable, the decode scale,
        decode seconds, detect seconds)."""
        start = time.perf_counter()
        image = decode_frame(frame, scale)
        decoded = time.perf_counter()
        if image is None:
            return None, scale, decoded - start, 0.0
        found = self.detector.detect(image)
        return found, scale, decoded - start, time.perf_counter() - decoded

    def _resolve(self, frame: CameraFrame, outcome: tuple) -> FrameDetections | None:
        found, scale, decode_s, detect_s = outcome
        self.timings["camera_decode"] += decode_s
        if found is None:
            self.counters["frames_undecodable"] += 1
            log.warning("camera frame %d (%s, %d bytes): undecodable, skipped", frame.sensor_ns,
                        frame.format, len(frame.data))
            return None
        scale = scale if frame.format == "jpeg" else 1
        self.timings["camera_detect"] += detect_s
        self.counters["frames_detected"] += 1
        kept = [_scaled(d, scale) for d in found if d.score >= self.config.score_threshold]
        self.counters["detections"] += len(kept)
        self._cache = FrameDetections(frame.sensor_ns, frame.calibration, kept, scale)
        return self._cache

    def _scale(self, frame: CameraFrame) -> int:
        if self.config.decode_scale:
            return self.config.decode_scale
        cal = frame.calibration
        size = (cal.width, cal.height) if cal is not None else self.image_size
        layout = getattr(self.detector, "layout", None)
        input_hw = getattr(layout, "input_hw", None)
        if size is None or input_hw is None:
            return 1
        r = min(input_hw[0] / size[1], input_hw[1] / size[0])  # the detector's letterbox scale
        return max((s for s in _REDUCED if s * r <= 1.0), default=1)

    def _nearest(self, t_ns: int) -> CameraFrame | None:
        if not self._frames:
            return None
        stamps = np.fromiter((f.sensor_ns for f in self._frames), np.int64, len(self._frames))
        return self._frames[int(np.argmin(np.abs(stamps - t_ns)))]

    def finish(self) -> None:
        self.counters["frames_unused"] += len(self._frames)
        self._frames.clear()
        self.close()

    def close(self) -> None:
        """Stop the detector thread (after the detection in progress; idempotent)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None


@dataclass
class DetectionRequest:
    """A frame chosen by ``CameraIntake.request``: its detections once ``result()`` is called
    (``ready``: known without a frame to detect: the cached one, or None)."""

    intake: CameraIntake
    frame: CameraFrame | None
    future: Future | None
    ready: FrameDetections | None

    def done(self) -> bool:
        """Whether ``result()`` returns without waiting for the detector thread."""
        return self.future is None or self.future.done()

    def shot(self) -> tuple[int, CameraCalibration | None] | None:
        """(exposure time ns, calibration) of the frame whose detections ``result()`` gives,
        known before them; None where there is no frame for the window."""
        if self.frame is not None:
            return self.frame.sensor_ns, self.frame.calibration
        if self.ready is not None:
            return self.ready.t_ns, self.ready.calibration
        return None

    def result(self) -> FrameDetections | None:
        if self.future is None or self.frame is None:
            return self.ready
        future, self.future = self.future, None
        self.ready = self.intake._resolve(self.frame, future.result())
        return self.ready


def _scaled(det: Detection, scale: int) -> Detection:
    if scale == 1:
        return det
    x1, y1, x2, y2 = det.box_xyxy
    return Detection((x1 * scale, y1 * scale, x2 * scale, y2 * scale), det.score, det.label,
                     det.mask)
