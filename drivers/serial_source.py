"""A live serial source (NMEA GNSS, Xsens Xbus) that survives the device going away.

One reader thread per port: it opens the port with pyserial, reads whatever bytes are waiting,
splits them with a framer (``NmeaFramer``, ``XbusFramer``: anything with ``feed(bytes) ->
list[bytes]``), turns each frame into a raw message with ``make_message(frame, host_ns)`` and
pushes it into the sink.

Host stamp: ``host_ns = time.time_ns()`` taken right after the read that completed the frame
(int64 ns since the Unix epoch, UTC). A frame split over two reads gets the stamp of the second.

When the port errors or disappears (USB unplugged, pty master closed) the source logs one
WARNING line on logger ``drivers.serial`` and retries opening the same path with exponential
backoff (``backoff_s = (first, max)`` seconds, doubling: 0.1, 0.2, 0.4, 0.8, 1.6, 1.6, ... by
default, so a device that comes back is picked up at most 1.6 s later plus the time to open it);
when it opens again it logs one INFO line. Nothing is logged per retry. Bytes buffered in the
framer at the loss are kept, so a frame cut in half by the loss is rejected by its checksum (and
the frames after it found by resynchronisation), never spliced silently.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from types import TracebackType
from typing import Protocol

import serial

from drivers.messages import RawMessage, RawSink

log = logging.getLogger("drivers.serial")


class Framer(Protocol):
    """Splits a byte stream into frames."""

    def feed(self, data: bytes) -> list[bytes]: ...


MessageFactory = Callable[[bytes, int], RawMessage | None]


class SerialSourceError(RuntimeError):
    """Misuse of a ``SerialSource`` (an invalid backoff, a second start)."""


class SerialSource:
    """Reads ``port`` at ``baudrate`` on a thread and pushes one raw message per frame.

    ``counters``: ``bytes`` read, ``frames`` framed, ``messages`` pushed, ``reconnects``
    (successful re-opens after a loss), ``losses``, ``sink_errors`` (exceptions from
    ``make_message`` or ``sink.push``, logged and counted; the source goes on).
    """

    def __init__(
        self,
        port: str,
        baudrate: int,
        framer: Framer,
        make_message: MessageFactory,
        sink: RawSink,
        *,
        backoff_s: tuple[float, float] = (0.1, 1.6),
        read_timeout_s: float = 0.05,
        read_size: int = 4096,
    ) -> None:
        if not 0 < backoff_s[0] <= backoff_s[1]:
            raise SerialSourceError(
                f"backoff_s must be (first, max) with 0 < first <= max: {backoff_s}"
            )
        self.port = port
        self.baudrate = baudrate
        self.framer = framer
        self.make_message = make_message
        self.sink = sink
        self.backoff_s = backoff_s
        self.read_timeout_s = read_timeout_s
        self.read_size = read_size
        self.counters: Counter[str] = Counter()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def connected(self) -> bool:
        """True while the port is open."""
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the port is open (True) or ``timeout_s`` passes (False)."""
        return self._connected.wait(timeout_s)

    def start(self) -> None:
        if self._thread is not None:
            raise SerialSourceError(f"serial source {self.port} already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"serial:{self.port}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> SerialSource:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ----------------------------------------------------------------------- thread

    def _open(self) -> serial.SerialBase:
        return serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.read_timeout_s)

    def _run(self) -> None:
        delay = self.backoff_s[0]
        down_since: float | None = None  # monotonic time the port went away; None while fine
        ever_connected = False
        while not self._stop.is_set():
            try:
                port = self._open()
            except (serial.SerialException, OSError, ValueError) as exc:
                if down_since is None:
                    down_since = time.monotonic()
                    log.warning("serial %s unavailable (%s); retrying with backoff", self.port, exc)
                self._stop.wait(delay)
                delay = min(delay * 2.0, self.backoff_s[1])
                continue
            if down_since is not None:
                log.info(
                    "serial %s recovered after %.2f s", self.port, time.monotonic() - down_since
                )
                if ever_connected:
                    self.counters["reconnects"] += 1
            down_since = None
            ever_connected = True
            delay = self.backoff_s[0]
            self._connected.set()
            try:
                self._read_until_error(port)
            except (serial.SerialException, OSError) as exc:
                self.counters["losses"] += 1
                down_since = time.monotonic()
                log.warning("serial %s lost (%s); reconnecting with backoff", self.port, exc)
            finally:
                self._connected.clear()
                with contextlib.suppress(serial.SerialException, OSError):
                    port.close()

    def _read_until_error(self, port: serial.SerialBase) -> None:
        while not self._stop.is_set():
            waiting = port.in_waiting
            data = port.read(min(max(waiting, 1), self.read_size))
            if not data:
                continue
            host_ns = time.time_ns()
            self.counters["bytes"] += len(data)
            for frame in self.framer.feed(data):
                self.counters["frames"] += 1
                try:
                    msg = self.make_message(frame, host_ns)
                    if msg is not None:
                        self.sink.push(msg)
                        self.counters["messages"] += 1
                except Exception:
                    # The sink is someone else's code: one bad frame or a failing consumer must
                    # not end the acquisition of every later frame.
                    self.counters["sink_errors"] += 1
                    log.exception(
                        "serial %s: message for a %d-byte frame failed", self.port, len(frame)
                    )
