"""Time series of pose samples (int64 ns stamps, float rows) in amortised-growth buffers, with
windowed reads and trimming: what :class:`edge.pose.track.PoseTrack` keeps per source."""

from __future__ import annotations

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

    def append(self, t_ns: int, row) -> None:
        if self._n == len(self._t):
            self._t = np.concatenate([self._t, np.empty_like(self._t)])
            self._v = np.concatenate([self._v, np.empty_like(self._v)])
        if self._n and t_ns < self._t[self._n - 1]:
            self._sorted = False
        self._t[self._n] = t_ns
        self._v[self._n] = row
        self._n += 1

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
