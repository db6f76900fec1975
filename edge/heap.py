"""Handing the heap's free pages back to the system, for processes that run for hours.

glibc's malloc raises its mmap threshold to the size of the largest block freed (up to 32 MiB),
so after the first frames and LiDAR windows their multi-megabyte numpy buffers come from the
heap instead of mappings of their own, and the pages they free stay with the process. Replaying
a 600 s camera drive in one process, the main-process RSS grew 199 -> 359 MiB over 545 s of
data; with ``malloc_trim`` once a minute of data it grew 182 -> 249 MiB (the rest was the
observations and the gyro log the replay then still kept). :func:`trim` hands those pages back
(glibc also releases the free pages inside the heap, not only at its top); it costs well under
a millisecond, so the replay, the daemon and the window worker call it every few seconds
(:class:`HeapTrimmer`). Elsewhere (musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time

try:
    _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    _malloc_trim.argtypes = [ctypes.c_size_t]
    _malloc_trim.restype = ctypes.c_int
except (OSError, AttributeError):  # not glibc
    _malloc_trim = None


def trim() -> bool:
    """Return the heap's free pages to the system; False where the C library cannot."""
    if _malloc_trim is None:
        return False
    _malloc_trim(0)
    return True


class HeapTrimmer:
    """:func:`trim` at most once every ``interval_s`` of monotonic time (``maybe``)."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = interval_s
        self.trims = 0
        self._next = time.monotonic() + interval_s

    def maybe(self) -> None:
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.interval_s
            self.trims += trim()
