"""Camera sources of the daemon: none, a live OAK (``drivers.oak``), or the frames of a recording
played at their recorded rate through the same RawSink interface (a box without a camera).

``RecordedCamera`` reads only the camera topics of the MCAP file (the topic map skips the rest
without decoding) on its own thread and pushes each ``CameraFrame`` when it is due:

- ``delay_ns`` None: re-timed to the live clock. The first frame is due at ``start``; every frame
  keeps its spacing, and its ``host_ns`` and ``sensor_ns`` move by the same offset (so a box with
  live LiDAR and a recorded camera sees frames stamped now);
- ``delay_ns`` given: each frame is due at its recorded ``host_ns + delay_ns`` and its
  ``sensor_ns`` moves by the same delay (a simulated rig that re-times the other streams of the
  same recording by the same whole seconds stays in step with it).

In both cases ``host_ns`` is the real push time, as a live source's.

Frames whose time has passed when they are read are still pushed (late, counted in ``late``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path

from drivers.messages import CameraFrame, RawSink
from edge.config import ReplayConfig
from edge.recording import layout
from edge.recording.replay import iter_raw

log = logging.getLogger(__name__)

_LATE_NS = 50_000_000  # pushed more than 50 ms after it was due


class RecordedCamera:
    """Frames of ``recording`` into ``sink`` at their recorded rate (see the module doc)."""

    def __init__(self, recording: str | Path, sink: RawSink, *, delay_ns: int | None = None):
        self.recording = Path(recording)
        self.sink = sink
        self.delay_ns = delay_ns
        self.frames_pushed = 0
        self.frames_failed = 0
        self.late = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if not self.recording.is_file():
            raise FileNotFoundError(f"{self.recording}: camera recording not found")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera-recording", daemon=True)
        self._thread.start()
        log.info("camera: frames from %s", self.recording)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        topics = {layout.TOPIC_IMAGE: "camera", layout.TOPIC_CAMERA_INFO: "camera_info"}
        offset: int | None = self.delay_ns
        try:
            for msg in iter_raw(self.recording, config=ReplayConfig(topics=topics)):
                if not isinstance(msg, CameraFrame):
                    continue
                if offset is None:
                    offset = time.time_ns() - msg.host_ns
                due = msg.host_ns + offset
                while not self._stop.is_set():
                    wait = (due - time.time_ns()) / 1e9
                    if wait <= 0:
                        break
                    self._stop.wait(min(wait, 0.2))
                if self._stop.is_set():
                    return
                now = time.time_ns()
                if now - due > _LATE_NS:
                    self.late += 1
                frame = dataclasses.replace(msg, host_ns=now, sensor_ns=msg.sensor_ns + offset)
                try:
                    self.sink.push(frame)
                    self.frames_pushed += 1
                except Exception:
                    self.frames_failed += 1
                    log.exception("camera: the sink rejected a recorded frame")
        except Exception as exc:
            self.error = exc
            log.exception("camera: reading %s failed; camera stopped", self.recording)
            return
        log.info("camera: end of %s after %d frames", self.recording, self.frames_pushed)
