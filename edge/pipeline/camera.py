"""The camera path's two halves. The intake (``CameraIntake``) holds the encoded frames as they
arrive and gives each LiDAR window the one frame nearest its mid time (within
``max_frame_age_s``); every other frame is released undecoded, so a 10 fps camera costs about
two decodes and detections per second at the default five-sweep windows. ``FrameDetector``
decodes and detects that frame as part of the window's stage (edge.pipeline.window_stage), so
the detection runs where the window runs: in a worker process beside the LiDAR path, or here.

Frames are JPEG or PNG (``CameraFrame.format``); JPEG is decoded at 1/``decode_scale`` of its
size straight from the DCT (OpenCV's reduced modes), as the detector letterboxes to its input
size anyway; boxes come back in pixels of the original image. Undecodable frames are counted
(``frames_undecodable``) and skipped.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np

from drivers.messages import CameraCalibration, CameraFrame
from edge.errors import ConfigError, InputError
from edge.perception.association import AssociationConfig
from edge.perception.detection import Detection, Detector

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = "models/stem_detector_int8.onnx"
_SCALES = (1, 2, 4, 8)  # JPEG reductions OpenCV decodes straight from the DCT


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
        if self.decode_scale not in (0, *_SCALES):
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


def _opencv() -> ModuleType:
    """OpenCV, which decodes the frames. Not a core dependency (the sim and oak extras install
    it), and imported only here: a LiDAR-only run does without it (and its 15 MiB)."""
    try:
        import cv2
    except ImportError as exc:
        raise ConfigError(
            "the camera path decodes its frames with OpenCV, which is not installed: "
            "pip install opencv-python-headless (or the oak extra), or use --camera off"
        ) from exc
    return cv2


def decode_frame(frame: CameraFrame, scale: int) -> np.ndarray | None:
    """The frame's image as BGR uint8, JPEG at 1/scale of its size; None when undecodable."""
    cv2 = _opencv()
    buf = np.frombuffer(frame.data, np.uint8)
    if buf.size == 0:
        return None
    flag = cv2.IMREAD_COLOR
    if frame.format == "jpeg" and scale > 1:
        flag = getattr(cv2, f"IMREAD_REDUCED_COLOR_{scale}")
    try:
        image = cv2.imdecode(buf, flag)
    except cv2.error:
        return None
    return image


@dataclass
class FrameDetector:
    """One frame's detections: the frame decoded (JPEG at 1/scale, see ``CameraPathConfig``),
    the detector run on it, the scores below ``config.score_threshold`` dropped, the boxes
    returned in pixels of the original image. It runs wherever the window's stage runs
    (edge.pipeline.window_stage). ``detector`` None: the ONNX model ``config.model`` names,
    opened where the first frame is detected or by ``prepare`` (so that a process that only
    hands its frames to a worker opens no session of its own); pickled into a worker, an
    OnnxDetector opens its own session there. ``image_size``: (width, height) px of frames
    that carry no calibration (the rig's)."""

    config: CameraPathConfig
    detector: Detector | None = None
    image_size: tuple[int, int] | None = None

    def prepare(self) -> Detector:
        """OpenCV loaded and the detector opened (the config's model where none was given), in
        this process: a ConfigError (no OpenCV) or InputError (no model) here rather than at
        the first frame. Returns the detector."""
        _opencv()
        if self.detector is None:
            self.detector = load_detector(self.config)
        return self.detector

    def detect(self, frame: CameraFrame, counters: Counter[str], seconds: Counter[str]
               ) -> FrameDetections | None:
        """The frame's detections; None where it is undecodable (counted
        ``frames_undecodable`` and logged). Counts ``frames_detected`` and ``detections`` into
        ``counters``, the seconds of ``camera_decode`` and ``camera_detect`` into ``seconds``."""
        scale = self.decode_scale(frame)
        start = time.perf_counter()
        image = decode_frame(frame, scale)
        decoded = time.perf_counter()
        seconds["camera_decode"] += decoded - start
        if image is None:
            counters["frames_undecodable"] += 1
            log.warning("camera frame %d (%s, %d bytes): undecodable, skipped", frame.sensor_ns,
                        frame.format, len(frame.data))
            return None
        found = self.prepare().detect(image)
        seconds["camera_detect"] += time.perf_counter() - decoded
        scale = scale if frame.format == "jpeg" else 1
        kept = [_scaled(d, scale) for d in found if d.score >= self.config.score_threshold]
        counters["frames_detected"] += 1
        counters["detections"] += len(kept)
        return FrameDetections(frame.sensor_ns, frame.calibration, kept, scale)

    def decode_scale(self, frame: CameraFrame) -> int:
        """The JPEG reduction for ``frame``: the config's, or (0, auto) the largest that still
        gives the detector its full input resolution."""
        if self.config.decode_scale:
            return self.config.decode_scale
        cal = frame.calibration
        size = (cal.width, cal.height) if cal is not None else self.image_size
        layout = getattr(self.prepare(), "layout", None)
        input_hw = getattr(layout, "input_hw", None)
        if size is None or input_hw is None:
            return 1
        r = min(input_hw[0] / size[1], input_hw[1] / size[0])  # the detector's letterbox scale
        return max((s for s in _SCALES if s * r <= 1.0), default=1)


class CameraIntake:
    """Camera frames in (``push``), the frame for a window out (``frame_for``): the encoded
    frames are held until a window takes one or they are released undecoded."""

    def __init__(self, config: CameraPathConfig) -> None:
        self.config = config
        self.counters: Counter[str] = Counter()
        self._frames: deque[CameraFrame] = deque()
        self._last: CameraFrame | None = None  # the frame the last window took
        #: the newest frame's time, and its spacing from the one before (int64 ns; None: not
        #: known yet)
        self.newest_ns: int | None = None
        self.period_ns: int | None = None

    def push(self, frame: CameraFrame) -> None:
        self.counters["frames"] += 1
        if self._frames and frame.sensor_ns <= self._frames[-1].sensor_ns:
            self.counters["frames_out_of_order"] += 1
            return
        self._frames.append(frame)
        if self.newest_ns is not None:
            self.period_ns = frame.sensor_ns - self.newest_ns
        self.newest_ns = frame.sensor_ns
        horizon = frame.sensor_ns - int(self.config.buffer_s * 1e9)
        while self._frames and self._frames[0].sensor_ns < horizon:
            self._frames.popleft()
            self.counters["frames_expired"] += 1

    def frame_for(self, t_ns: int) -> CameraFrame | None:
        """The frame nearest ``t_ns`` (int64 ns) within ``max_frame_age_s`` (the last window's
        frame included), or None (counted ``windows_without_frame``). Frames older than the
        chosen one are released undecoded (``frames_skipped``)."""
        frame = self.peek(t_ns)
        if frame is None:
            self.counters["windows_without_frame"] += 1
            return None
        if frame is self._last:
            return frame
        while self._frames and self._frames[0].sensor_ns < frame.sensor_ns:
            self._frames.popleft()
            self.counters["frames_skipped"] += 1
        self._last = self._frames.popleft()
        return frame

    def peek(self, t_ns: int) -> CameraFrame | None:
        """The frame ``frame_for(t_ns)`` would give now, neither taken nor counted."""
        max_age = int(self.config.max_frame_age_s * 1e9)
        frame = self._nearest(t_ns)
        last = self._last
        if (last is not None and abs(last.sensor_ns - t_ns) <= max_age
                and (frame is None or abs(last.sensor_ns - t_ns) <= abs(frame.sensor_ns - t_ns))):
            return last
        if frame is None or abs(frame.sensor_ns - t_ns) > max_age:
            return None
        return frame

    def _nearest(self, t_ns: int) -> CameraFrame | None:
        if not self._frames:
            return None
        stamps = np.fromiter((f.sensor_ns for f in self._frames), np.int64, len(self._frames))
        return self._frames[int(np.argmin(np.abs(stamps - t_ns)))]

    def finish(self) -> None:
        self.counters["frames_unused"] += len(self._frames)
        self._frames.clear()


def _scaled(det: Detection, scale: int) -> Detection:
    if scale == 1:
        return det
    x1, y1, x2, y2 = det.box_xyxy
    return Detection((x1 * scale, y1 * scale, x2 * scale, y2 * scale), det.score, det.label,
                     det.mask)
