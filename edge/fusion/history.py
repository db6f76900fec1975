"""One tree's observations over time, in bounded memory: what the GNSS drift model (observation
times and weights) and the residual-learning paper's temporal filters (the DBH sequence) need.

A tree seen for a few seconds keeps every observation as its own entry. A tree seen for hours (a
parked vehicle, a stem beside a landing) would make the map grow without bound, and every update
of it cost more (the drift model's sums run over the whole sequence), so beyond
:data:`MAX_ENTRIES` entries the two entries closest in time are merged into one: the DBH values
by inverse-variance weighting (the merged sigma is that of the weighted mean), the time as the
observations' mean time, the counts added. The sequence then keeps an even resolution of about
its time span / MAX_ENTRIES.

What that changes, beyond MAX_ENTRIES observations only:

- the drift model treats the observations of one entry as simultaneous: the GNSS averaging
  factor K(tau) stays within a factor exp(+-delta / tau) of the whole sequence's, delta the
  widest time span of an entry;
- the temporal filters run over the entries as over observations (a merged entry is one better
  observation); the default fusion (the Kalman filter) never reads this sequence.

Times are int64 ns; DBH and its random sigma in cm.
"""

from __future__ import annotations

import numpy as np

#: entries a tree keeps at most (a stem passed on a drive has 40-150 observations: all kept)
MAX_ENTRIES = 256
#: entries a history's buffers grow by (at most GROW - 1 unused: 0.5 KiB)
GROW = 16


class History:
    """Entries in time order: ``t_ns`` (int64), ``values_cm`` (DBH), ``sigmas_cm`` (its random
    sigma) and ``counts`` (observations per entry), each a read-only view of ``len(self)``.

    Held in buffers grown GROW entries at a time up to MAX_ENTRIES + 1 (an observation later
    than the others, the usual case, is written in place)."""

    __slots__ = ("_f", "_n", "_t")

    def __init__(self, t_ns: np.ndarray, values_cm: np.ndarray, sigmas_cm: np.ndarray,
                 counts: np.ndarray | None = None) -> None:
        t = np.array(t_ns, dtype=np.int64).reshape(-1)
        f = np.stack([np.asarray(values_cm, dtype=np.float64).reshape(-1),
                      np.asarray(sigmas_cm, dtype=np.float64).reshape(-1),
                      np.ones(t.size) if counts is None
                      else np.asarray(counts, dtype=np.float64).reshape(-1)], axis=1)
        if f.shape[0] != t.size or t.size == 0:
            raise ValueError("a history needs one time, value, sigma and count per entry")
        order = np.argsort(t, kind="stable")
        self._t, self._f, self._n = t[order], f[order], t.size
        self._compact()

    @classmethod
    def first(cls, t_ns: int, value_cm: float, sigma_cm: float) -> History:
        """The history of one observation."""
        return cls(np.array([t_ns]), np.array([value_cm]), np.array([sigma_cm]))

    def __len__(self) -> int:
        return self._n

    @property
    def t_ns(self) -> np.ndarray:
        return self._view(self._t[: self._n])

    @property
    def values_cm(self) -> np.ndarray:
        return self._view(self._f[: self._n, 0])

    @property
    def sigmas_cm(self) -> np.ndarray:
        return self._view(self._f[: self._n, 1])

    @property
    def counts(self) -> np.ndarray:
        return self._view(self._f[: self._n, 2])

    @staticmethod
    def _view(a: np.ndarray) -> np.ndarray:
        a = a.view()
        a.setflags(write=False)
        return a

    def add(self, t_ns: int, value_cm: float, sigma_cm: float) -> None:
        """One more observation (at any time; kept in time order)."""
        n = self._n
        if n and t_ns < self._t[n - 1]:  # out of order: rare
            k = int(np.searchsorted(self._t[:n], t_ns, side="right"))
            self._t = np.insert(self._t[:n], k, t_ns)
            self._f = np.insert(self._f[:n], k, (value_cm, sigma_cm, 1.0), axis=0)
        else:
            if n == self._t.size:
                grow = min(n + GROW, MAX_ENTRIES + 1) - n
                self._t = np.concatenate([self._t, np.zeros(grow, np.int64)])
                self._f = np.concatenate([self._f, np.zeros((grow, 3))])
            self._t[n] = t_ns
            self._f[n] = (value_cm, sigma_cm, 1.0)
        self._n = n + 1
        self._compact()

    def heterogeneity_cm2(self, expected_cm2: float = 0.0) -> float:
        """The DBH readings' spread beyond what they declare, cm^2: the DerSimonian-Laird
        estimate tau^2 of an extra per-entry variance, (Q - (n - 1) - W e) / (W - sum w^2 / W)
        with w = 1 / sigma^2 (the random sigmas), W = sum w, Q the weighted squared deviations
        from the weighted mean and e = ``expected_cm2`` a variance the readings are expected to
        scatter by besides (the outline seen from changing directions); 0 for fewer than 3
        entries or no excess."""
        if self._n < 3:
            return 0.0
        v, w = self._f[: self._n, 0], self._f[: self._n, 1] ** -2.0
        big_w = float(w.sum())
        q = float(w @ (v - (w @ v) / big_w) ** 2) - big_w * expected_cm2
        return max(0.0, (q - (self._n - 1)) / (big_w - float(w @ w) / big_w))

    def merged(self, other: History) -> History:
        """The history of both trees' observations."""
        return History(np.concatenate([self.t_ns, other.t_ns]),
                       np.concatenate([self.values_cm, other.values_cm]),
                       np.concatenate([self.sigmas_cm, other.sigmas_cm]),
                       np.concatenate([self.counts, other.counts]))

    def _compact(self) -> None:
        """Merge the pair of neighbouring entries closest in time (the oldest of equal pairs)
        until at most MAX_ENTRIES are left."""
        while self._n > MAX_ENTRIES:
            n, t, f = self._n, self._t, self._f
            i = int(np.argmin(np.diff(t[:n])))
            (v_i, s_i, c_i), (v_j, s_j, c_j) = f[i], f[i + 1]
            w_i, w_j = s_i**-2, s_j**-2
            t[i] += (int(t[i + 1] - t[i]) * int(c_j)) // int(c_i + c_j)
            f[i] = ((w_i * v_i + w_j * v_j) / (w_i + w_j), (w_i + w_j) ** -0.5, c_i + c_j)
            t[i + 1 : n - 1] = t[i + 2 : n]
            f[i + 1 : n - 1] = f[i + 2 : n]
            self._n = n - 1
