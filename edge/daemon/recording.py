"""The daemon's recorder: every raw message to MCAP on its own thread, files rotated by size, and
a free-disk floor.

Files are ``<dir>/edge_<UTC start, YYYYmmddTHHMMSSZ>_<nnn>.mcap``, each a complete recording
(rig and config attached, readable by ``edge info``/``edge replay``). A file is closed and the
next one opened once ``bytes_written`` reaches ``max_file_bytes``. Every ``disk_check_s`` the free
space of the file system is read (``shutil.disk_usage``); below ``min_free_bytes`` the open file
is closed and recording stops (one ERROR line); once the free space is back above the floor plus
``resume_margin_bytes`` it resumes in a new file (one INFO line). Processing never waits on the
recorder: messages reach it through a bounded queue, and what does not fit is counted as
``not_recorded``; it takes them in batches, every ``BATCH_S``. When the streams go quiet (nothing
for 0.5 s) the open chunk is handed to the OS, so an idle recorder that is killed loses nothing.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

from drivers.messages import RawMessage
from edge.config import RecordingConfig
from edge.daemon.config import DaemonRecordingConfig
from edge.daemon.queues import KindQueue, QueueClosed
from edge.recording.recorder import Recorder

log = logging.getLogger(__name__)

FreeBytes = Callable[[Path], int]

#: the recorder thread takes what came in the last BATCH_S seconds at once: woken for every
#: message it spent twice the CPU of the recording itself on the wake-ups (and so did the
#: threads that queue the messages)
BATCH_S = 0.05


def _free_bytes(path: Path) -> int:
    return shutil.disk_usage(path).free


class RotatingRecorder:
    """Raw messages in (``push``, from any thread), MCAP files out (on the ``recorder`` thread).

    ``free_bytes(dir)`` reads the free space (replaceable so a test can simulate a full disk
    without filling one). ``files``: every file opened, in order; ``recording``: True while a file
    is open; ``counters``: ``recorded``, ``not_recorded`` (queue full or recording stopped),
    ``rotations``, ``disk_stops``, ``write_errors``."""

    def __init__(
        self,
        directory: str | Path,
        config: DaemonRecordingConfig,
        mcap: RecordingConfig,
        *,
        rig_toml: str | None,
        config_toml: str | None,
        queue_bound: int,
        free_bytes: FreeBytes = _free_bytes,
    ) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.config = config
        self.mcap = mcap
        self.rig_toml = rig_toml
        self.config_toml = config_toml
        self.free_bytes = free_bytes
        self.queue = KindQueue("recorder", {}, total_bound=queue_bound)
        self.files: list[Path] = []
        self.counters: dict[str, int] = dict.fromkeys(
            ("recorded", "not_recorded", "rotations", "disk_stops", "write_errors"), 0
        )
        self._recorder: Recorder | None = None
        self._stopped_for_disk = False
        self._next_check = 0.0
        self._stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        self._thread: threading.Thread | None = None

    @property
    def recording(self) -> bool:
        return self._recorder is not None

    @property
    def current_file(self) -> Path | None:
        return self._recorder.path if self._recorder is not None else None

    def push(self, msg: RawMessage) -> None:
        """Queue one message for recording (RawSink); never blocks (a full queue drops it,
        counted in ``queue.dropped``)."""
        self.queue.push(msg)

    def stats(self) -> dict[str, object]:
        """Counters (``not_recorded`` includes the queue's drops), the open file and its size."""
        out: dict[str, object] = dict(self.counters)
        out["not_recorded"] = self.counters["not_recorded"] + sum(self.queue.dropped.values())
        out["queue_depth"] = len(self.queue)
        rec = self._recorder
        out["file"] = str(rec.path) if rec is not None else None
        out["files"] = len(self.files)
        return out

    def start(self) -> None:
        self._check_disk(force=True)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Record what is queued, then close the file (index and summary written)."""
        self.queue.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("recorder: did not drain its queue within %.0f s", timeout_s)
            self._thread = None
        self._close()

    def flush(self) -> None:
        """Hand the open chunk to the OS (called when streams go quiet)."""
        rec = self._recorder
        if rec is not None:
            rec.flush()

    # ------------------------------------------------------------------------------ thread
    def _run(self) -> None:
        while True:
            try:
                batch = self.queue.get_all(timeout_s=0.5)
            except QueueClosed:
                return
            self._check_disk()
            if not batch:  # the streams went quiet for 0.5 s: hand the open chunk to the OS
                self.flush()
                continue
            for msg in batch:
                self._record(msg)
            time.sleep(BATCH_S)

    def _record(self, msg: RawMessage) -> None:
        if self._recorder is None:
            self.counters["not_recorded"] += 1
            return
        try:
            self._recorder.push(msg)
            self.counters["recorded"] += 1
            if self._recorder.bytes_written >= self.config.max_file_bytes:
                self.counters["rotations"] += 1
                self._close()
                self._open()
        except (OSError, ValueError) as exc:
            self.counters["write_errors"] += 1
            self.counters["not_recorded"] += 1
            log.error("recorder: write to %s failed (%s); recording stops", self.current_file, exc)
            self._close()
            self._stopped_for_disk = True

    def _check_disk(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_check:
            return
        self._next_check = now + self.config.disk_check_s
        free = self.free_bytes(self.dir)
        floor = self.config.min_free_bytes
        if self._recorder is not None and free < floor:
            self.counters["disk_stops"] += 1
            log.error(
                "recording stopped: %d MiB free on %s, below the floor of %d MiB; processing "
                "goes on", free >> 20, self.dir, floor >> 20,
            )
            self._close()
            self._stopped_for_disk = True
        elif self._recorder is None:
            if free >= floor + (self.config.resume_margin_bytes if self._stopped_for_disk else 0):
                if self._stopped_for_disk:
                    log.info("recording resumes: %d MiB free on %s", free >> 20, self.dir)
                self._stopped_for_disk = False
                self._open()
            elif not self._stopped_for_disk:
                self._stopped_for_disk = True
                log.error(
                    "recording not started: %d MiB free on %s, below the floor of %d MiB; "
                    "processing goes on", free >> 20, self.dir, floor >> 20,
                )

    def _open(self) -> None:
        path = self.dir / f"edge_{self._stamp}_{len(self.files):03d}.mcap"
        try:
            self._recorder = Recorder(
                path, rig_toml=self.rig_toml, config_toml=self.config_toml, config=self.mcap
            )
        except OSError as exc:
            self.counters["write_errors"] += 1
            log.error("recorder: cannot open %s (%s); recording stops", path, exc)
            self._stopped_for_disk = True
            return
        self.files.append(path)
        log.info("recording to %s", path)

    def _close(self) -> None:
        rec, self._recorder = self._recorder, None
        if rec is not None:
            try:
                rec.close()
            except OSError as exc:
                self.counters["write_errors"] += 1
                log.error("recorder: closing %s failed (%s)", rec.path, exc)
