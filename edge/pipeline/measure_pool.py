"""Breast-height measurement on another core: a worker process fed whole windows.

measure_stem is pure (the candidate's points and the config in, an observation or a rejection
out), so it can run in another process with the same result bit for bit. The pipeline submits
each window's candidates as one batch and folds the results into the tree map in submission
order (each batch's Future, consumed in order), so the map is the same as with measurement
in-process, whatever the worker's timing.

The worker is ``python -m edge.pipeline.measure_pool`` on a pair of pipes (length-prefixed
pickles: the MeasureConfig first, then one batch per message; one reply per batch, in order).
A plain subprocess rather than multiprocessing: nothing of the parent is re-imported or forked
(safe beside the daemon's threads and Zenoh sessions, and under scripts without a main guard),
and it imports only the measurement code. A worker that dies fails the pending Futures with
MeasureWorkerError.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import BinaryIO

from edge.errors import EdgeError
from edge.measure.config import MeasureConfig
from edge.measure.types import Rejection, StemObservation, StemPoints

log = logging.getLogger(__name__)

Result = StemObservation | Rejection
BatchResult = tuple[list[Result], float]  # results in the batch's order, worker seconds

_LEN = struct.Struct("<Q")


class MeasureWorkerError(EdgeError):
    """The measurement worker process failed or exited."""


def measure_batch(points: list[StemPoints], config: MeasureConfig | None) -> BatchResult:
    """measure_stem of each candidate, in order; with the seconds it took (perf_counter)."""
    from edge.measure.stem import measure_stem

    start = time.perf_counter()
    out = [measure_stem(p, config) for p in points]
    return out, time.perf_counter() - start


def _write(stream: BinaryIO, obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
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


class MeasurePool:
    """A measurement worker process for batches of candidates measured with ``config``.

    ``submit`` returns a Future of (results in the batch's order, worker seconds); the replies
    come in submission order. ``close`` stops the worker (idempotent)."""

    def __init__(self, config: MeasureConfig) -> None:
        root = str(Path(__file__).resolve().parents[2])  # the checkout holding edge/
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "edge.pipeline.measure_pool"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._in, self._out = self._proc.stdin, self._proc.stdout
        self._futures: deque[Future[BatchResult]] = deque()
        self._lock = threading.Lock()
        self._closed = False
        _write(self._in, config)
        self._reader = threading.Thread(target=self._read_replies, name="measure-replies",
                                        daemon=True)
        self._reader.start()

    def submit(self, points: list[StemPoints]) -> Future[BatchResult]:
        future: Future[BatchResult] = Future()
        with self._lock:
            if self._closed or self._proc.poll() is not None:
                raise MeasureWorkerError("the measurement worker is not running")
            self._futures.append(future)
        try:
            _write(self._in, points)
        except (BrokenPipeError, OSError) as exc:
            raise MeasureWorkerError(f"the measurement worker is gone ({exc})") from exc
        return future

    def _read_replies(self) -> None:
        while True:
            try:
                reply = _read(self._out)
            except Exception as exc:  # a garbled reply: the worker is not usable
                log.error("measurement worker reply unreadable: %s", exc)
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
        code = self._proc.wait()
        with self._lock:
            left, self._futures = list(self._futures), deque()
        for future in left:
            future.set_exception(MeasureWorkerError(
                f"the measurement worker exited (status {code}) with a batch unmeasured"))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        with contextlib.suppress(OSError):
            self._in.close()  # the worker ends at the end of its input
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout=30)
        self._out.close()

    def __enter__(self) -> MeasurePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main() -> int:
    """The worker: read the config, then measure batches until the input ends."""
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a stray print must not corrupt the replies
    config = _read(inp)
    if not isinstance(config, MeasureConfig):
        return 2
    import edge.measure.stem  # noqa: F401  (once, before the first batch)

    while (points := _read(inp)) is not None:
        try:
            reply: tuple[str, object] = ("ok", measure_batch(points, config))  # type: ignore[arg-type]
        except Exception as exc:  # raised in the caller by the batch's Future
            reply = ("error", exc)
        try:
            try:
                _write(out, reply)
            except (pickle.PicklingError, TypeError, AttributeError):  # nothing written yet
                _write(out, ("error", MeasureWorkerError(f"measurement failed: {reply[1]!r}")))
        except BrokenPipeError:
            return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
