"""The bounded queue between the driver threads and one consumer thread, with a drop policy per
message kind.

Driver threads ``push`` (it never blocks: a blocked UDP thread would only move the loss into the
kernel, where it is harder to see); the consumer ``get``s in arrival order. Each kind has its own
bound and policy:

- ``"reject"``: at the bound the arriving message is dropped and counted (LiDAR, NMEA, Xbus: the
  loss is never silent; ``dropped[kind]`` and a rate-limited WARNING);
- ``"newest"``: at the bound the oldest waiting message of that kind is dropped, counted, and the
  new one queued (camera frames: the newest frame wins).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping
from typing import Literal

from drivers.messages import CameraFrame, LidarPacket, NmeaSentence, RawMessage, XbusMessage

log = logging.getLogger(__name__)

Policy = Literal["reject", "newest"]
_WARN_EVERY_S = 10.0


def kind_of(msg: RawMessage) -> str:
    """``lidar`` | ``camera`` | ``nmea`` | ``xbus``."""
    if isinstance(msg, LidarPacket):
        return "lidar"
    if isinstance(msg, NmeaSentence):
        return "nmea"
    if isinstance(msg, XbusMessage):
        return "xbus"
    if isinstance(msg, CameraFrame):
        return "camera"
    raise TypeError(f"not a raw message: {type(msg).__name__}")


class QueueClosed(Exception):
    """``get`` on a closed queue that has been drained."""


class KindQueue:
    """A FIFO of raw messages bounded per kind (``bounds``: kind -> messages; ``policies``: kind
    -> policy, default ``reject``). Thread-safe. ``pushed``/``dropped``: counters by kind."""

    def __init__(
        self,
        name: str,
        bounds: Mapping[str, int],
        policies: Mapping[str, Policy] | None = None,
        total_bound: int | None = None,
    ) -> None:
        self.name = name
        self.bounds = dict(bounds)
        self.policies: dict[str, Policy] = dict(policies or {})
        self.total_bound = total_bound
        self.pushed: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.peak_depth = 0
        self._depth: Counter[str] = Counter()
        self._items: deque[tuple[str, RawMessage]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._last_warn: dict[str, float] = {}

    def push(self, msg: RawMessage) -> bool:
        """Queue ``msg``; False when it was dropped (counted). Never blocks."""
        kind = kind_of(msg)
        with self._cond:
            if self._closed:
                self.dropped[kind] += 1
                return False
            bound = self.bounds.get(kind, self.total_bound or 1 << 30)
            full = self._depth[kind] >= bound or (
                self.total_bound is not None and len(self._items) >= self.total_bound
            )
            if full:
                if self.policies.get(kind, "reject") == "newest" and self._depth[kind] > 0:
                    self._drop_oldest(kind)
                else:
                    self.dropped[kind] += 1
                    self._warn(kind)
                    return False
            self._items.append((kind, msg))
            self._depth[kind] += 1
            self.pushed[kind] += 1
            self.peak_depth = max(self.peak_depth, len(self._items))
            self._cond.notify()
            return True

    def _drop_oldest(self, kind: str) -> None:
        for i, (k, _) in enumerate(self._items):
            if k == kind:
                del self._items[i]
                self._depth[kind] -= 1
                self.dropped[kind] += 1
                return

    def _warn(self, kind: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(kind, -1e9) >= _WARN_EVERY_S:
            self._last_warn[kind] = now
            log.warning(
                "queue %s full: dropping %s messages (%d dropped so far, bound %d)",
                self.name,
                kind,
                self.dropped[kind],
                self.bounds.get(kind, self.total_bound or 0),
            )

    def get(self, timeout_s: float | None = None) -> RawMessage | None:
        """The oldest message; None after ``timeout_s`` without one; QueueClosed once closed
        and empty."""
        with self._cond:
            if not self._wait(timeout_s):
                return None
            kind, msg = self._items.popleft()
            self._depth[kind] -= 1
            return msg

    def get_all(self, timeout_s: float | None = None) -> list[RawMessage]:
        """Every queued message, oldest first, once there is one; [] after ``timeout_s`` without
        one; QueueClosed once closed and empty. One wake-up for a batch: for a consumer that
        need not see each message the moment it comes (the recorder)."""
        with self._cond:
            if not self._wait(timeout_s):
                return []
            items, self._items = self._items, deque()
            self._depth.clear()
            return [msg for _, msg in items]

    def _wait(self, timeout_s: float | None) -> bool:
        """With the lock held: whether a message is queued, waiting up to ``timeout_s`` for one;
        QueueClosed once closed and empty."""
        if not self._items:
            if self._closed:
                raise QueueClosed(self.name)
            self._cond.wait(timeout_s)
            if not self._items:
                if self._closed:
                    raise QueueClosed(self.name)
                return False
        return True

    def close(self) -> None:
        """No more pushes (they are counted as dropped); ``get`` drains what is queued."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def depths(self) -> dict[str, int]:
        with self._cond:
            return {k: v for k, v in self._depth.items() if v}

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
