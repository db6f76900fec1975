"""Time for the OAK camera: depthai's host-synchronised steady-clock stamps to UTC ns.

depthai stamps a frame with the end of its exposure on the host-synchronised steady clock
(``dai.Clock.now()``, CLOCK_MONOTONIC on Linux); these helpers turn that into the middle of the
exposure in int64 ns since the Unix epoch (UTC). No depthai import: the clocks are passed in.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Callable

OFFSET_REFRESH_NS = 1_000_000_000


def timedelta_ns(value: datetime.timedelta) -> int:
    """A depthai duration or steady-clock time point (``datetime.timedelta``, microsecond
    resolution) as int nanoseconds, exactly."""
    return (value.days * 86_400 + value.seconds) * 1_000_000_000 + value.microseconds * 1_000


class SteadyToUtc:
    """Maps depthai's host-synchronised steady-clock stamps (ns) to UTC ns since the epoch.

    ``offset_ns = wall - steady``, sampled ``samples`` times with the steady clock read on both
    sides of the wall clock; the sample with the shortest bracket wins, so the offset's error is
    at most half that bracket (microseconds). ``steady_now_ns`` is ``dai.Clock.now()`` in ns
    (live) or any monotonic clock (tests)."""

    def __init__(
        self,
        steady_now_ns: Callable[[], int],
        wall_now_ns: Callable[[], int] = time.time_ns,
        *,
        samples: int = 5,
    ) -> None:
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self._steady = steady_now_ns
        self._wall = wall_now_ns
        self._samples = samples
        self.offset_ns = 0
        self.bracket_ns = 0
        self.measured_at_ns = 0
        self.measure()

    def measure(self) -> int:
        """Re-measure the offset; returns it (ns)."""
        best: tuple[int, int] | None = None
        for _ in range(self._samples):
            before = self._steady()
            wall = self._wall()
            after = self._steady()
            bracket = after - before
            if best is None or bracket < best[0]:
                best = (bracket, wall - (before + after) // 2)
        assert best is not None
        self.bracket_ns, self.offset_ns = best
        self.measured_at_ns = self._steady()
        return self.offset_ns

    def refresh_if_older(self, age_ns: int = OFFSET_REFRESH_NS) -> None:
        """Re-measure when the last measurement is older than ``age_ns`` (follows NTP slew)."""
        if self._steady() - self.measured_at_ns >= age_ns:
            self.measure()

    def to_utc_ns(self, steady_ns: int) -> int:
        """The UTC time (ns since the epoch) of a steady-clock time (ns)."""
        return int(steady_ns) + self.offset_ns


def exposure_middle_ns(timestamp: datetime.timedelta, exposure: datetime.timedelta) -> int:
    """Steady-clock ns of the middle of the exposure of a frame stamped (by depthai) at the end of
    its exposure."""
    return timedelta_ns(timestamp) - timedelta_ns(exposure) // 2
