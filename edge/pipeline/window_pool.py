"""The window stage on another core: a worker process fed whole windows.

``run_window`` (edge.pipeline.window_stage: stem finding, camera association, breast-height
measurement) is pure, so it can run in another process with the same result bit for bit. The
pipeline submits each window's job and folds the results into the tree map in submission order
(each job's Future, consumed in order), so the map is the same as in-process, whatever the
worker's timing.

The worker talks on a pair of pipes (length-prefixed pickles: the WindowSettings first, then
one WindowJob, or DetectionJob, per message; one reply per message, in order, the first saying
that the worker is ready: it has loaded what the settings need, the camera path's detector
included, so that a worker that cannot start fails the pool's construction with the error that
stopped it). It is started one of two ways (``start``):

- ``spawn``: a fresh interpreter, ``python -m edge.pipeline.window_pool``, a plain subprocess
  rather than multiprocessing: nothing of the parent is re-imported or forked, so it is safe
  beside the daemon's threads and Zenoh sessions and under scripts without a main guard; it
  pays for importing numpy, scipy and the stage's code (about 0.5 s of CPU).
- ``fork``: a fork of this process, which has all of that loaded already; only where the
  process runs no other Python thread (a replay from the command line), since a fork copies
  no thread but every lock. The child closes every inherited descriptor but its two pipes and
  stderr, and leaves with ``os._exit``.

``auto`` (the default) forks where that is safe and os.fork exists, else spawns. A worker that
dies fails the pending Futures with WindowWorkerError.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import BinaryIO, Literal

from edge import heap
from edge.errors import EdgeError
from edge.pipeline.window_stage import (
    DetectionJob,
    DetectionResult,
    WindowJob,
    WindowResult,
    WindowSettings,
    detect_frame,
    run_window,
)

log = logging.getLogger(__name__)

_LEN = struct.Struct("<Q")


class WindowWorkerError(EdgeError):
    """The window worker process failed or exited."""


def _pickle(obj: object) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _write(stream: BinaryIO, data: bytes) -> None:
    stream.write(_LEN.pack(len(data)))
    stream.write(data)
    stream.flush()


def _read_exact(stream: BinaryIO, n: int) -> bytes | None:
    chunks, left = [], n
    while left:
        chunk = stream.read(left)
        if not chunk:
            return None
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read(stream: BinaryIO) -> object | None:
    """The next message, or None at the end of the stream."""
    head = _read_exact(stream, _LEN.size)
    if head is None:
        return None
    body = _read_exact(stream, _LEN.unpack(head)[0])
    if body is None:
        return None
    return pickle.loads(body)


class WindowPool:
    """A worker process running ``run_window`` on the jobs it is given, with ``settings``.

    The constructor returns once the worker is ready (it raises what stopped the worker from
    getting ready, e.g. the camera path's InputError for a missing model). ``submit`` returns a
    Future of the job's WindowResult (a DetectionJob's: its DetectionResult); the replies come in
    submission order.
    A job is pickled in the caller and written to the worker by the pool's writer thread: a
    window's points are several times a pipe's buffer, and the worker reads the next job only
    when it is done with the last, so the caller never waits for it. ``close`` stops the
    worker (idempotent). ``replies``: the results (or errors) set so far, each counted once
    its Future is done."""

    def __init__(self, settings: WindowSettings,
                 start: Literal["auto", "fork", "spawn"] = "auto") -> None:
        if start == "auto":
            start = "fork" if hasattr(os, "fork") and threading.active_count() == 1 else "spawn"
        self.start_method = start
        self._proc: subprocess.Popen | _Forked
        if start == "fork":
            self._proc, self._in, self._out = _fork_worker()
        else:
            self._proc, self._in, self._out = _spawn_worker()
        self._ready: Future[None] = Future()
        self._futures: deque[Future] = deque([self._ready])
        self.replies = 0
        self._lock = threading.Lock()
        self._closed = False
        self._outbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._outbox.put(_pickle(settings))
        self._writer = threading.Thread(target=self._write_jobs, name="window-jobs",
                                        daemon=True)
        self._reader = threading.Thread(target=self._read_replies, name="window-replies",
                                        daemon=True)
        self._writer.start()
        self._reader.start()
        try:
            self._ready.result()
        except BaseException:
            self.close()
            raise

    def submit(self, job: WindowJob | DetectionJob) -> Future[WindowResult | DetectionResult]:
        future: Future[WindowResult | DetectionResult] = Future()
        data = _pickle(job)
        with self._lock:
            if self._closed or self._proc.poll() is not None:
                raise WindowWorkerError("the window worker is not running")
            self._futures.append(future)
            self._outbox.put(data)
        return future

    def _write_jobs(self) -> None:
        """The writer thread: the queued messages to the worker, then the end of its input."""
        while (data := self._outbox.get()) is not None:
            try:
                _write(self._in, data)
            except OSError as exc:  # the worker is gone: the reader fails what is pending
                log.error("window worker input closed: %s", exc)
                break
        with contextlib.suppress(OSError):
            self._in.close()  # the worker ends at the end of its input

    def _read_replies(self) -> None:
        while True:
            try:
                reply = _read(self._out)
            except Exception as exc:  # a garbled reply: the worker is not usable
                log.error("window worker reply unreadable: %s", exc)
                reply = None
            if reply is None:
                break
            with self._lock:
                future = self._futures.popleft()
            kind, value = reply
            if kind == "ok":
                future.set_result(value)
            else:
                future.set_exception(value)
            self.replies += 1  # after the Future is done: a poller that sees it finds it done
        code = self._proc.wait()
        with self._lock:
            left, self._futures = list(self._futures), deque()
        for future in left:
            what = "before it was ready" if future is self._ready else "with a window unprocessed"
            future.set_exception(WindowWorkerError(
                f"the window worker exited (status {code}) {what}"))
            self.replies += 1

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._outbox.put(None)
        self._writer.join(timeout=30)
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout=30)
        self._out.close()

    def __enter__(self) -> WindowPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _spawn_worker() -> tuple[subprocess.Popen, BinaryIO, BinaryIO]:
    root = str(Path(__file__).resolve().parents[2])  # the checkout holding edge/
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen([sys.executable, "-m", "edge.pipeline.window_pool"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    assert proc.stdin is not None and proc.stdout is not None
    return proc, proc.stdin, proc.stdout


def _fork_worker() -> tuple[_Forked, BinaryIO, BinaryIO]:
    jobs_r, jobs_w = os.pipe()
    replies_r, replies_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the worker: serve, and never return into the parent's code
        code = 1
        try:
            keep = sorted({2, jobs_r, replies_w})
            for lo, hi in zip([3, *(k + 1 for k in keep)], [*keep, os.sysconf("SC_OPEN_MAX")],
                              strict=True):
                if lo < hi:
                    os.closerange(lo, hi)
            sys.stdout = sys.stderr
            code = _serve(os.fdopen(jobs_r, "rb"), os.fdopen(replies_w, "wb"))
        finally:
            os._exit(code)
    os.close(jobs_r)
    os.close(replies_w)
    return _Forked(pid), os.fdopen(jobs_w, "wb"), os.fdopen(replies_r, "rb")


class _Forked:
    """A forked worker's handle: the part of subprocess.Popen's interface the pool uses
    (``poll`` and ``wait`` may be called from two threads at once)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._lock = threading.Lock()

    def poll(self) -> int | None:
        with self._lock:
            if self.returncode is None:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self.poll()) is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired("window worker", timeout or 0.0)
            time.sleep(0.005)
        return code

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)


def _run(job: object, settings: WindowSettings) -> object:
    """What the worker replies to a message: None to the settings (it is ready, the camera
    path's detector loaded), a DetectionResult to a DetectionJob, else the job's WindowResult."""
    if job is settings:
        if settings.camera is not None:
            settings.camera.prepare()
        return None
    if isinstance(job, DetectionJob):
        return detect_frame(job, settings)
    return run_window(job, settings)  # type: ignore[arg-type]


def _serve(inp: BinaryIO, out: BinaryIO) -> int:
    """The worker's loop: read the settings and get ready, then run windows until the input
    ends."""
    settings = _read(inp)
    if not isinstance(settings, WindowSettings):
        return 2
    trimmer = heap.HeapTrimmer()  # the frames' and windows' buffers back to the system
    job: object = settings
    while job is not None:
        try:
            reply: tuple[str, object] = ("ok", _run(job, settings))
        except Exception as exc:  # raised in the caller by the job's Future
            reply = ("error", exc)
        try:
            try:
                data = _pickle(reply)
            except (pickle.PicklingError, TypeError, AttributeError):
                data = _pickle(("error", WindowWorkerError(f"window failed: {reply[1]!r}")))
            _write(out, data)
        except BrokenPipeError:
            return 0
        trimmer.maybe()
        job = _read(inp)
    return 0


def main() -> int:
    """The spawned worker (``python -m edge.pipeline.window_pool``) on stdin and stdout."""
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a stray print must not corrupt the replies
    return _serve(inp, out)


if __name__ == "__main__":
    raise SystemExit(main())
