"""Time series of pose samples (int64 ns stamps, float rows) in amortised-growth buffers, with
windowed reads and trimming: what :class:`edge.pose.track.PoseTrack` keeps per source."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class Series:
    """Samples of one source in amortised-growth buffers: int64 stamps and float rows.

    Appends are O(1); a sample older than the newest marks the series for one stable sort at
    the next read (sources deliver in time order, so this is rare). ``window`` gives the index
    range that brackets a set of query times, so a query costs O(log N + window), not O(N).
    """

    def __init__(self, width: int) -> None:
        self._t = np.empty(256, np.int64)
        self._v = np.empty((256, width), float)
        self._n = 0
        self._sorted = True

    def __len__(self) -> int:
        return self._n

    def append(self, t_ns: int, row) -> bool:
        """Add a sample; returns whether it went after every earlier one (no resort)."""
        if self._n == len(self._t):
            self._t = np.concatenate([self._t, np.empty_like(self._t)])
            self._v = np.concatenate([self._v, np.empty_like(self._v)])
        in_order = not self._n or bool(t_ns >= self._t[self._n - 1])
        if not in_order:
            self._sorted = False
        self._t[self._n] = t_ns
        self._v[self._n] = row
        self._n += 1
        return in_order

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,) int64, values (N, width)) in time order; views, not copies."""
        if not self._sorted:
            order = np.argsort(self._t[: self._n], kind="stable")
            self._t[: self._n] = self._t[: self._n][order]
            self._v[: self._n] = self._v[: self._n][order]
            self._sorted = True
        return self._t[: self._n], self._v[: self._n]

    def drop_before(self, t_ns: int, keep: int = 1) -> int:
        """Forget the samples older than ``t_ns`` except the newest ``keep`` of them (what a
        query at ``t_ns`` still brackets); returns how many were dropped. The buffers shrink
        when they are mostly empty, so a series trimmed regularly holds a bounded memory."""
        t, _ = self.arrays()
        cut = max(int(np.searchsorted(t, t_ns, side="left")) - keep, 0)
        if cut == 0:
            return 0
        n = self._n - cut
        cap = len(self._t)
        if cap > 256 and n < cap // 4:  # mostly empty: a smaller buffer
            cap = max(256, 2 * n)
            t_new = np.empty(cap, np.int64)
            v_new = np.empty((cap, self._v.shape[1]), float)
            t_new[:n] = self._t[cut : self._n]
            v_new[:n] = self._v[cut : self._n]
            self._t, self._v = t_new, v_new
        else:
            self._t[:n] = self._t[cut : self._n]
            self._v[:n] = self._v[cut : self._n]
        self._n = n
        return cut

    def window(self, t_min: int, t_max: int, margin: int = 1, end: int | None = None) -> slice:
        """The slice of samples spanning [t_min, t_max] plus ``margin`` samples either side,
        among the first ``end`` (all when None)."""
        t, _ = self.arrays()
        n = self._n if end is None else end
        lo = int(np.searchsorted(t[:n], t_min, side="left")) - margin
        hi = int(np.searchsorted(t[:n], t_max, side="right")) + margin
        return slice(max(min(lo, n - 1), 0), min(hi, n))

    def count_upto(self, t_ns: int | None) -> int:
        """How many samples are at or before ``t_ns`` (all when None)."""
        if t_ns is None:
            return self._n
        t, _ = self.arrays()
        return int(np.searchsorted(t, t_ns, side="right"))


class Derived:
    """Values computed per sample of a :class:`Series` that no later sample changes (e.g. the
    IMU attitude at a heading's time once IMU samples bracket it), kept for a bounded run of
    consecutive sample indices so that repeated queries over the same samples reuse them.

    The owner keeps the indices right: ``shift`` when the series drops samples from its
    front, ``clear`` when a sample is inserted out of order (indices move)."""

    #: the most values kept (a query reads a few tens of samples)
    LIMIT = 256

    def __init__(self) -> None:
        self._lo = 0  # sample index of self._v[0]
        self._v: np.ndarray | None = None

    def clear(self) -> None:
        self._v = None

    def shift(self, dropped: int, valid_from: int = 0) -> None:
        """The series dropped its first ``dropped`` samples; forget the values of the samples
        (new indices) before ``valid_from`` too."""
        if self._v is None:
            return
        self._lo -= dropped
        cut = max(valid_from - self._lo, 0)
        if cut >= len(self._v):
            self._v = None
        elif cut:
            self._v, self._lo = self._v[cut:], self._lo + cut

    def next_missing(self, final_end: int) -> int | None:
        """Where the cached run ends, if the samples from there to ``final_end`` (exclusive)
        can be computed now and appended with ``put`` (at most LIMIT of them); else None."""
        if self._v is None:
            return None
        end = self._lo + len(self._v)
        return end if end < final_end <= end + self.LIMIT else None

    def put(self, start: int, values: np.ndarray) -> None:
        """Append the final values of samples ``start:`` to the cached run ending at
        ``start`` (from ``next_missing``)."""
        assert self._v is not None and start == self._lo + len(self._v)
        joined = np.concatenate([self._v, values])[-self.LIMIT :]
        self._v, self._lo = joined, start + len(values) - len(joined)

    def get(
        self, lo: int, hi: int, final: Callable[[], tuple[int, int]],
        compute: Callable[[int, int], np.ndarray],
    ) -> np.ndarray:
        """The values of samples ``lo:hi``: cached ones, and ``compute(a, b)`` (the values of
        samples a:b, an array along axis 0) for the rest; those with an index in
        ``final()`` = [first, end) are kept for later calls (asked only when computing)."""
        v, c_lo = self._v, self._lo
        c_hi = c_lo + (0 if v is None else len(v))
        if v is not None and c_lo <= lo and hi <= c_hi:
            return v[lo - c_lo : hi - c_lo]
        extend = v is not None and c_lo <= lo <= c_hi
        start = c_hi if extend else lo
        fresh = compute(start, hi)
        out = np.concatenate([v[lo - c_lo :], fresh]) if extend else fresh
        first, end = final()
        keep_lo, keep_hi = max(start, first), min(hi, end)
        if keep_hi > keep_lo:
            new = fresh[keep_lo - start : keep_hi - start]
            if extend and keep_lo == start:  # contiguous: one longer run
                joined = np.concatenate([v, new])[-self.LIMIT :]
                self._v, self._lo = joined, c_hi + len(new) - len(joined)
            else:
                new = new[-self.LIMIT :]
                self._v, self._lo = new.copy(), keep_hi - len(new)
        return out
