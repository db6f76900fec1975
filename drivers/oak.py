"""OAK camera (Luxonis, depthai v3): live RGB frames, JPEG-encoded on the device, with the
device's own calibration and UTC stamps, pushed into a RawSink as CameraFrame.

depthai is the optional extra ``oak`` (``pip install 'edge[oak]'``): it is imported lazily, only by
``import_depthai`` (called from ``OakSource.start`` and ``open_oak_or_none``), so this module and
the rest of the package import and work without it.

Pipeline (device side): ``Camera`` on ``CAM_A`` -> ``requestOutput((width, height), NV12, CROP,
fps)`` -> ``VideoEncoder`` (MJPEG, ``jpeg_quality``) -> an output queue of ``queue_size`` frames,
non-blocking: when the host falls behind, the device drops the oldest queued frame, so the newest
frame always wins and a slow sink never stalls the camera. One host thread drains the queue.

Stamps: depthai stamps a frame with the end of its exposure on the host-synchronised steady clock
(``dai.Clock.now()``, CLOCK_MONOTONIC on Linux); ``sensor_ns`` is the middle of the exposure
(``timestamp - exposure / 2``) moved to UTC by an offset to ``time.time_ns()`` measured at start
and re-measured every second (``drivers.oak_clock.SteadyToUtc``). ``host_ns`` is ``time.time_ns()``
when the host thread dequeued the frame.

Calibration: at start, ``calibration_from_handler`` on the device's EEPROM calibration for the
requested output size; on each frame, when the frame carries an ``ImgTransformation`` with
intrinsics (depthai v3 does), the calibration it describes (what the device really cropped and
scaled), converted by the same rules (``drivers.oak_calibration``). Unchanged calibrations are
reused, so the recorder sees one object per distinct calibration.

Only ``OakSource._start_device`` and ``_open_device`` need a device; everything else (conversion,
clock, queue draining) runs against depthai's host-side classes and is tested without one.
"""

from __future__ import annotations

import datetime
import importlib
import logging
import os
import threading
import time
from types import ModuleType
from typing import Any

from drivers.messages import CameraCalibration, CameraFrame, RawSink
from drivers.oak_calibration import (
    OakCalibrationError,
    calibration_from_handler,
    calibration_from_transformation,
)
from drivers.oak_clock import (
    SteadyToUtc,
    exposure_middle_ns,
    timedelta_ns,
)

__all__ = [
    "NO_DEPTHAI",
    "NO_DEVICE",
    "OakCalibrationError",
    "OakError",
    "OakSource",
    "OakUnavailable",
    "SteadyToUtc",
    "calibration_from_handler",
    "camera_frame_from_encoded",
    "exposure_middle_ns",
    "import_depthai",
    "open_oak_or_none",
    "timedelta_ns",
]

log = logging.getLogger(__name__)

NO_DEVICE = "no OAK camera found"
NO_DEPTHAI = "depthai not installed (pip install 'edge[oak]')"
LIDAR_ONLY = "continuing LiDAR-only"

"""How often (ns) the steady-clock to UTC offset is re-measured while frames flow."""

QUEUE_POLL = datetime.timedelta(milliseconds=200)
"""How long one wait on the output queue lasts, so ``stop`` is noticed within this time."""


class OakError(Exception):
    """Base of the OAK driver's errors."""


class OakUnavailable(OakError):
    """No usable OAK: depthai missing (``missing_depthai``) or too old, no device, or the device
    could not be opened. The runtime carries on LiDAR-only (``open_oak_or_none``)."""

    def __init__(self, message: str, *, missing_depthai: bool = False) -> None:
        super().__init__(message)
        self.missing_depthai = missing_depthai


def import_depthai() -> ModuleType:
    """depthai (>= 3), imported on first use. Raises OakUnavailable when it is absent or older.

    depthai logs a native warning line on import when USB is not reachable (containers);
    ``DEPTHAI_LEVEL`` defaults to ``error`` here so the no-device path prints one line only.
    Set ``DEPTHAI_LEVEL=warn`` to see depthai's own warnings."""
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        dai = importlib.import_module("depthai")
    except ImportError as exc:
        raise OakUnavailable(NO_DEPTHAI, missing_depthai=True) from exc
    version = str(getattr(dai, "__version__", "0"))
    if not version.split(".")[0].isdigit() or int(version.split(".")[0]) < 3:
        raise OakUnavailable(
            f"depthai {version} is installed but edge needs depthai>=3 "
            "(pip install -U 'edge[oak]')",
            missing_depthai=True,
        )
    return dai


def camera_frame_from_encoded(
    frame: Any, *, host_ns: int, clock: SteadyToUtc, calibration: CameraCalibration | None
) -> CameraFrame:
    """A CameraFrame from one ``depthai.EncodedFrame`` (MJPEG): the JPEG bytes as the device
    encoded them, ``sensor_ns`` the UTC middle of the exposure."""
    middle = exposure_middle_ns(frame.getTimestamp(), frame.getExposureTime())
    data = bytes(frame.getData())
    return CameraFrame(int(host_ns), clock.to_utc_ns(middle), data, "jpeg", calibration)


class OakSource:
    """Live OAK RGB frames into ``sink`` as CameraFrame (JPEG, calibration attached).

    ``width`` x ``height`` pixels at ``fps`` frames per second from ``socket`` (a
    CameraBoardSocket name, ``CAM_A`` is the RGB camera), JPEG ``jpeg_quality`` (1-100), at most
    ``queue_size`` frames waiting on the host. ``device_id``: a device's id or name (first found
    when None). ``frames_pushed``, ``frames_dropped`` (sequence-number gaps: frames the device
    dropped because the host was behind) and ``frames_failed`` (frames the host could not
    convert or the sink rejected: each costs that frame only) count what happened; ``error`` holds
    what stopped the thread, if anything did. ``fallback_calibration`` (e.g. the rig's
    ``[camera]``) is used, with a warning, when the device carries no calibration for ``socket``;
    without one, such a device is an OakCalibrationError."""

    def __init__(
        self,
        sink: RawSink,
        *,
        width: int = 1280,
        height: int = 800,
        fps: float = 10,
        jpeg_quality: int = 90,
        queue_size: int = 4,
        socket: str = "CAM_A",
        device_id: str | None = None,
        frame_id: str = "camera_optical",
        fallback_calibration: CameraCalibration | None = None,
    ) -> None:
        if width <= 0 or height <= 0 or width % 2 or height % 2:
            raise ValueError(f"OAK output size must be positive and even, got {width}x{height}")
        if not fps > 0:
            raise ValueError(f"OAK fps must be > 0, got {fps}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"OAK jpeg_quality must be 1..100, got {jpeg_quality}")
        if queue_size < 1:
            raise ValueError(f"OAK queue_size must be >= 1, got {queue_size}")
        self.sink = sink
        self.width, self.height, self.fps = width, height, float(fps)
        self.jpeg_quality, self.queue_size = jpeg_quality, queue_size
        self.socket, self.device_id, self.frame_id = socket, device_id, frame_id
        self.fallback_calibration = fallback_calibration
        self.calibration: CameraCalibration | None = None
        self.frames_pushed = 0
        self.frames_dropped = 0
        self.frames_failed = 0
        self.error: BaseException | None = None
        self._last_sequence: int | None = None
        self._calibrations: dict[tuple[Any, ...], CameraCalibration | None] = {}
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: Any = None
        self._pipeline: Any = None
        self._device: Any = None
        self._clock: SteadyToUtc | None = None

    # -- device-only ---------------------------------------------------------------------------
    def _start_device(self, dai: ModuleType) -> Any:
        """Open the device, build and start the pipeline; returns the output queue."""
        device = _open_device(dai, self.device_id)
        try:
            socket = getattr(dai.CameraBoardSocket, self.socket, None)
            if socket is None:
                raise ValueError(f"no OAK camera socket {self.socket!r} (CAM_A is the RGB camera)")
            self.calibration = self.calibration_for(device.readCalibration(), socket)
            pipeline = dai.Pipeline(device)
            camera = pipeline.create(dai.node.Camera).build(socket, sensorFps=self.fps)
            output = camera.requestOutput(
                (self.width, self.height), dai.ImgFrame.Type.NV12, dai.ImgResizeMode.CROP, self.fps
            )
            encoder = pipeline.create(dai.node.VideoEncoder).build(
                output,
                frameRate=self.fps,
                profile=dai.VideoEncoderProperties.Profile.MJPEG,
                quality=self.jpeg_quality,
            )
            queue = encoder.out.createOutputQueue(maxSize=self.queue_size, blocking=False)
            pipeline.start()
        except BaseException:
            device.close()
            raise
        self._pipeline, self._device = pipeline, device
        return queue

    def calibration_for(self, handler: Any, socket: Any) -> CameraCalibration:
        """The calibration of this source's output from a device's ``CalibrationHandler``, or the
        fallback calibration (warned) when the handler has none usable for ``socket``."""
        try:
            return calibration_from_handler(
                handler, socket, self.width, self.height, frame_id=self.frame_id
            )
        except OakCalibrationError as exc:
            fallback = self.fallback_calibration
            if fallback is None or (fallback.width, fallback.height) != (self.width, self.height):
                raise OakCalibrationError(
                    f"OAK {self.socket}: no usable calibration on the device ({exc}) and no "
                    f"fallback calibration of {self.width}x{self.height}: give the rig a "
                    "[camera] of that size"
                ) from exc
            log.warning("OAK %s: %s; using the fallback calibration", self.socket, exc)
            return fallback

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Open the camera and start the draining thread. Raises OakUnavailable (no depthai, no
        device, device not openable) or OakCalibrationError."""
        if self._thread is not None:
            raise OakError("OakSource already started")
        dai = import_depthai()
        queue = self._start_device(dai)
        clock = SteadyToUtc(lambda: timedelta_ns(dai.Clock.now()))
        self.attach(queue, clock, dai.MessageQueue.QueueException)

    def attach(self, queue: Any, clock: SteadyToUtc, closed_error: type[BaseException]) -> None:
        """Start draining ``queue`` (a ``depthai.MessageQueue`` of EncodedFrame) on a thread;
        ``closed_error`` is what the queue raises once closed. ``start`` calls this; tests call it
        with a host-side queue."""
        self._queue, self._clock = queue, clock
        self._stopping.clear()
        self._thread = threading.Thread(
            target=self._drain, args=(closed_error,), name="oak-drain", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and the pipeline; idempotent."""
        self._stopping.set()
        if self._queue is not None:
            self._queue.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None
        if self._device is not None:
            self._device.close()
            self._device = None

    def __enter__(self) -> OakSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True while the draining thread runs."""
        return self._thread is not None and self._thread.is_alive()

    # -- host side -----------------------------------------------------------------------------
    def _frame_calibration(self, frame: Any) -> CameraCalibration | None:
        transformation = frame.getTransformation()
        key = (
            tuple(transformation.getSize()),
            tuple(map(tuple, transformation.getIntrinsicMatrix())),
            tuple(transformation.getDistortionCoefficients()),
        )
        if key not in self._calibrations:
            try:
                from_frame = calibration_from_transformation(transformation, frame_id=self.frame_id)
            except OakCalibrationError as exc:
                log.warning("OAK: frame calibration unusable (%s); using the device's", exc)
                from_frame = None
            if from_frame is not None and not key[2] and self.calibration is not None:
                # A transformation without coefficients: the distortion (scale-invariant) is the
                # EEPROM's.
                from_frame = CameraCalibration(
                    from_frame.width,
                    from_frame.height,
                    from_frame.fx,
                    from_frame.fy,
                    from_frame.cx,
                    from_frame.cy,
                    self.calibration.dist,
                    self.frame_id,
                )
            self._calibrations[key] = from_frame
        return self._calibrations[key] or self.calibration

    def _handle(self, frame: Any, host_ns: int) -> None:
        assert self._clock is not None
        sequence = int(frame.getSequenceNum())
        if self._last_sequence is not None and sequence > self._last_sequence + 1:
            self.frames_dropped += sequence - self._last_sequence - 1
        self._last_sequence = sequence
        self._clock.refresh_if_older()
        try:
            msg = camera_frame_from_encoded(
                frame,
                host_ns=host_ns,
                clock=self._clock,
                calibration=self._frame_calibration(frame),
            )
            self.sink.push(msg)
        except Exception:
            self.frames_failed += 1
            if self.frames_failed == 1:
                log.exception("OAK: a frame was lost on the host (further losses only counted)")
            return
        self.frames_pushed += 1

    def _drain(self, closed_error: type[BaseException]) -> None:
        queue = self._queue
        try:
            while not self._stopping.is_set():
                frame = queue.get(QUEUE_POLL)
                if frame is not None:
                    self._handle(frame, time.time_ns())
        except closed_error:
            if not self._stopping.is_set():
                self.error = OakError("the OAK output queue closed: device disconnected?")
                log.error("OAK: output queue closed unexpectedly; camera stopped")
        except Exception as exc:
            self.error = exc
            log.exception("OAK: camera thread stopped")


def _open_device(dai: ModuleType, device_id: str | None) -> Any:
    """The first available device (or the one named ``device_id``); OakUnavailable otherwise.
    Listing devices first keeps the no-device path at ~0.5 s instead of the ~11 s an implicit
    ``dai.Pipeline()`` takes to fail."""
    infos = dai.Device.getAllAvailableDevices()
    if device_id is not None:
        infos = [i for i in infos if device_id in (i.deviceId, i.name)]
    if not infos:
        where = f" with id or name {device_id!r}" if device_id else ""
        raise OakUnavailable(NO_DEVICE + where)
    try:
        return dai.Device(infos[0])
    except RuntimeError as exc:
        raise OakUnavailable(f"OAK camera {infos[0].deviceId} could not be opened: {exc}") from exc


def open_oak_or_none(sink: RawSink, **options: Any) -> OakSource | None:
    """A started OakSource, or None after logging exactly one line (``"no OAK camera found:
    continuing LiDAR-only"``, ``"depthai not installed (...): continuing LiDAR-only"``, ...) when
    there is no depthai or no usable device. ``options`` are OakSource's keyword arguments.
    A calibration that cannot be converted still raises OakCalibrationError: that is a fault to
    fix, not an absent camera."""
    source = OakSource(sink, **options)
    try:
        source.start()
    except OakUnavailable as exc:
        log.warning("%s: %s", exc, LIDAR_ONLY)
        return None
    return source
