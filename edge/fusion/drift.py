"""The GNSS position bias as what it is: a slowly varying error common to every stem seen at the
same time, and how much of it a tree's many observations average out.

Model. The GNSS error in site ENU is a stationary first-order Gauss-Markov (exponentially
correlated) process b(t) of covariance C (the receiver's GST, the part of it that the pose config
calls a bias) and unknown correlation time tau: E[b(t) b(t')^T] = C exp(-|t - t'| / tau). A tree's
estimate is (close to) the mean of its n observations at times t_i, so its GNSS error is the mean
of b(t_i), of covariance K C with

    K(tau) = (1 / n^2) sum_ij exp(-|t_i - t_j| / tau),   1/n <= K <= 1.

K = 1 (the bias fully common to the tree's observations) is what the tree map assumes without
this module; it is right for a tree seen briefly against tau and far too wide for a tree seen over
several tau, as the RTK-float drift over a 20 s pass shows.

tau is not configured: it is read from the map itself. The observations of one tree scatter about
their mean by the random noise plus the part of b that varied while the tree was seen: per axis
E[s^2] = c (1 - K(tau)) + r (1 - 1/n) (c, r: mean GNSS-bias and random variances per axis). Each
tree where the GNSS bias dominates the other systematic parts (shape, heading x range, extrinsics,
whose view-dependent share would otherwise pass for drift) gives one tau_j, and the map uses the
median over those trees (robust to a tree with a wrong association). With no such tree, or no
excess scatter, tau is infinite and K = 1: the conservative floor.

Times are int64 ns; positions in site ENU metres; variances in m^2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

_NS = 1e9
#: candidate correlation times (s) for the per-tree solve; the top one stands for "infinite"
TAU_GRID_S = np.geomspace(0.25, 1.0e5, 160)
#: every 13th grid index and the last: the coarse pass of DriftMoments.tau_s
_COARSE = np.unique(np.append(np.arange(0, TAU_GRID_S.size, 13), TAU_GRID_S.size - 1))
#: a tree informs tau only with at least this many observations
MIN_OBS_FOR_TAU = 10
#: ... and the drift check's bias size (DriftMoments.drift_variance) with this many: the check
#: takes the median over at least MIN_TREES_FOR_DRIFT trees, which averages their few readings'
#: noise. Where a receiver says RTK fixed while it drifts as float and the windows are measured
#: a sweep at a time, a tree gets about a reading a second: at ten, five trees told only after
#: 30 s, and the drift had split stems into second copies by then (README, "the drift check's
#: trees")
MIN_OBS_FOR_DRIFT = 6
#: the drift check (:func:`shown_bias_var`): the GNSS-bias sigma the trees must show, in
#: multiples of the receiver's, before the map takes their word over the receiver's (on our
#: drives, whose receiver tells the truth, they showed at most 2.0x)
UNDERSTATED_FACTOR = 3.0
#: ... the trees it needs, and the least share 1 - K of the bias a tree's times let drift
MIN_TREES_FOR_DRIFT = 5
MIN_DRIFT_SHARE = 0.05


def gm_average_factor(
    t_ns: np.ndarray, tau_s: float | np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray | float:
    """K(tau): the variance of the weighted mean of a Gauss-Markov process sampled at ``t_ns``
    (int64 ns, any order) relative to its variance, for one tau or an array of them (s);
    ``weights`` (one per sample, > 0; equal when None) are normalised here:
    K = sum_ij w_i w_j exp(-|t_i - t_j| / tau) / (sum w)^2.

    O(n) per tau, vectorised over the taus: with a_i = t_i / tau sorted, sum_{j<i} w_j exp(a_j -
    a_i) is exp(L_{i-1} - a_i) for L the running log-sum-exp of log w + a (numpy's
    logaddexp.accumulate: no overflow for long spans)."""
    t = np.asarray(t_ns, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    t = t[order]
    n = t.size
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)[order]
    scalar = np.ndim(tau_s) == 0
    taus = np.atleast_1d(np.asarray(tau_s, dtype=np.float64))
    out = np.ones_like(taus)
    finite = np.isfinite(taus)
    if n > 1 and finite.any():
        w = w / w.sum()
        rel_s = (t - t[0]).astype(np.float64) / _NS
        a = rel_s[None, :] / taus[finite, None]  # (n_tau, n)
        running = np.logaddexp.accumulate(np.log(w)[None, :] + a, axis=1)
        cross = (w[None, 1:] * np.exp(running[:, :-1] - a[:, 1:])).sum(axis=1)
        out[finite] = np.sum(w**2) + 2.0 * cross
    return float(out[0]) if scalar else out


def gm_cross_factor(
    t_a_ns: np.ndarray,
    w_a: np.ndarray,
    t_b_ns: np.ndarray,
    w_b: np.ndarray,
    tau_s: float,
) -> float:
    """The correlation factor of two weighted means of one Gauss-Markov process:
    K_ab = sum_ij wa_i wb_j exp(-|ta_i - tb_j| / tau) with each weight vector normalised to sum
    1 (times int64 ns, any order; tau in s; 1 for an infinite tau). With one sample on one side
    it is the mean correlation of that sample with the other side's samples; K_aa is
    :func:`gm_average_factor`. The GNSS error of mean a minus that of mean b then has the
    covariance C (K_aa + K_bb - 2 K_ab).

    O((n_a + n_b) log n_b): running log-sum-exps over b sorted by time, one forward (samples of
    b before each a) and one backward (after)."""
    if not math.isfinite(tau_s):
        return 1.0
    ta = np.asarray(t_a_ns, dtype=np.int64)
    tb = np.asarray(t_b_ns, dtype=np.int64)
    if ta.size == 0 or tb.size == 0:
        return 0.0
    wa = np.asarray(w_a, dtype=np.float64)
    wb = np.asarray(w_b, dtype=np.float64)
    wa = wa / wa.sum()
    order = np.argsort(tb, kind="stable")
    tb, wb = tb[order], wb[order] / wb.sum()
    t0 = min(int(ta.min()), int(tb[0]))
    a = (ta - t0).astype(np.float64) / _NS / tau_s
    b = (tb - t0).astype(np.float64) / _NS / tau_s
    log_wb = np.log(np.maximum(wb, 1e-300))
    fwd = np.logaddexp.accumulate(log_wb + b)  # log sum_{j<=k} wb_j exp(b_j)
    bwd = np.logaddexp.accumulate((log_wb - b)[::-1])[::-1]  # log sum_{j>=k} wb_j exp(-b_j)
    k = np.searchsorted(tb, ta, side="right")  # b samples before (or at) each a sample
    before = np.where(k > 0, np.exp(fwd[np.maximum(k - 1, 0)] - a), 0.0)
    after = np.where(k < tb.size, np.exp(bwd[np.minimum(k, tb.size - 1)] + a), 0.0)
    return float(np.sum(wa * (before + after)))


@dataclass
class DriftMoments:
    """Running moments of one tree's observations for the drift model (equal weights).

    anchor_en: the first observation (m), the origin of the sums (no cancellation far from the
    site origin); n: observations; sum_d, sum_dd: sums of d = z - anchor (m) and of d d^T (m^2),
    the positions as fused; sum_r: sum of the per-axis random variances (m^2); sum_c: sum of
    the (2, 2) GNSS-bias covariances (m^2); sum_other: sum of the per-axis systematic variances
    other than the GNSS bias (m^2); sum_u, sum_du, sum_uu: over the readings fused without a
    heading correction (edge.fusion.heading_check), sums of their turn u = J (z - antenna)
    (m), of d u^T and of u u^T, so the scatter can be read as if those had been fused with a
    correction yaw too (at z - yaw u; ``yaw_rad`` below, rad; 0: as fused). A heading bias
    moves a stem's readings across the line of sight as the vehicle passes, which is no GNSS
    drift: read at the map's correction, the scatter leaves it out."""

    anchor_en: np.ndarray
    n: int
    sum_d: np.ndarray
    sum_dd: np.ndarray
    sum_r: float
    sum_c: np.ndarray
    sum_other: float
    sum_u: np.ndarray = field(default_factory=lambda: np.zeros(2))
    sum_du: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    sum_uu: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))

    @classmethod
    def first(
        cls, z_en: np.ndarray, r_cov: np.ndarray, c_cov: np.ndarray, s_cov: np.ndarray,
        u_en: np.ndarray | None = None,
    ) -> DriftMoments:
        """The moments of one observation at z_en (as fused) with random r_cov, GNSS-bias c_cov
        and total systematic s_cov (each (2, 2), m^2) and turn u_en (m; None: no antenna, or
        fused with a heading correction)."""
        m = cls(np.asarray(z_en, float)[:2].copy(), 0, np.zeros(2), np.zeros((2, 2)), 0.0,
                np.zeros((2, 2)), 0.0)
        m.add(z_en, r_cov, c_cov, s_cov, u_en)
        return m

    def add(
        self, z_en: np.ndarray, r_cov: np.ndarray, c_cov: np.ndarray, s_cov: np.ndarray,
        u_en: np.ndarray | None = None,
    ) -> None:
        """Add one observation (arguments as for :meth:`first`)."""
        d = np.asarray(z_en, float)[:2] - self.anchor_en
        c = np.asarray(c_cov, float)
        self.n += 1
        self.sum_d = self.sum_d + d
        self.sum_dd = self.sum_dd + np.outer(d, d)
        if u_en is not None:
            u = np.asarray(u_en, float)[:2]
            self.sum_u = self.sum_u + u
            self.sum_du = self.sum_du + np.outer(d, u)
            self.sum_uu = self.sum_uu + np.outer(u, u)
        self.sum_r += float(np.trace(r_cov)) / 2.0
        self.sum_c = self.sum_c + c
        self.sum_other += max(float(np.trace(s_cov) - np.trace(c)) / 2.0, 0.0)

    def merge(self, other: DriftMoments) -> None:
        """Pool another tree's moments into these (re-anchored at this anchor)."""
        shift = other.anchor_en - self.anchor_en
        self.sum_dd = (
            self.sum_dd
            + other.sum_dd
            + np.outer(shift, other.sum_d)
            + np.outer(other.sum_d, shift)
            + other.n * np.outer(shift, shift)
        )
        self.sum_du = self.sum_du + other.sum_du + np.outer(shift, other.sum_u)
        self.sum_u = self.sum_u + other.sum_u
        self.sum_uu = self.sum_uu + other.sum_uu
        self.sum_d = self.sum_d + other.sum_d + other.n * shift
        self.n += other.n
        self.sum_r += other.sum_r
        self.sum_c = self.sum_c + other.sum_c
        self.sum_other += other.sum_other

    # -- derived --------------------------------------------------------------------------------
    @property
    def mean_c(self) -> np.ndarray:
        """(2, 2) mean GNSS-bias covariance of the observations, m^2."""
        return self.sum_c / max(self.n, 1)

    def scatter(self, yaw_rad: float = 0.0) -> float:
        """Per-axis variance of the observations about their mean, m^2 (corrected by
        ``yaw_rad``: d - yaw u)."""
        if self.n < 2:
            return 0.0
        sum_d, sum_dd = self.sum_d, self.sum_dd
        if yaw_rad:
            sum_d = sum_d - yaw_rad * self.sum_u
            sum_dd = (sum_dd - yaw_rad * (self.sum_du + self.sum_du.T)
                      + yaw_rad * yaw_rad * self.sum_uu)
        mean = sum_d / self.n
        cov = sum_dd / self.n - np.outer(mean, mean)
        return max(float(np.trace(cov)) / 2.0, 0.0)

    def informative(self) -> bool:
        """Whether this tree can tell drift from other view-dependent scatter: enough
        observations, and a GNSS bias at least as large as the other systematic parts."""
        if self.n < MIN_OBS_FOR_TAU:
            return False
        c = float(np.trace(self.mean_c)) / 2.0
        return c > 0.0 and c >= self.sum_other / self.n

    def unexplained_scatter(self, t_ns: np.ndarray, tau_s: float,
                            counts: np.ndarray | None = None, yaw_rad: float = 0.0) -> float:
        """Per-axis variance (m^2) of the observations about their mean beyond what their random
        noise and the GNSS bias's drift over their times (at correlation time ``tau_s``, s)
        explain: scatter - r (1 - 1/n) - c (1 - K(tau)), at least 0; 0 below MIN_OBS_FOR_TAU
        observations. ``t_ns``, ``counts``, ``yaw_rad``: as for :meth:`tau_s`."""
        if self.n < MIN_OBS_FOR_TAU:
            return 0.0
        k = 1.0 if not math.isfinite(tau_s) else float(gm_average_factor(t_ns, tau_s, counts))
        c, excess = self._bias_and_excess(yaw_rad)
        return max(0.0, excess - c * (1.0 - k))

    def drift_variance(self, t_ns: np.ndarray, tau_s: float,
                       counts: np.ndarray | None = None, yaw_rad: float = 0.0) -> float | None:
        """The per-axis variance (m^2) of a GNSS bias of correlation time ``tau_s`` (s, finite)
        that makes these observations scatter as they do beyond their random noise and all
        their other systematic parts (those taken as varying from reading to reading: the low
        side): (excess - other) / (1 - K(tau)), whatever the receiver's sigma says. None below
        MIN_OBS_FOR_DRIFT observations, or where 1 - K < MIN_DRIFT_SHARE (times too close
        together to show the drift). ``t_ns``, ``counts``, ``yaw_rad``: as for :meth:`tau_s`."""
        if self.n < MIN_OBS_FOR_DRIFT:
            return None
        share = 1.0 - float(gm_average_factor(t_ns, tau_s, counts))
        if share < MIN_DRIFT_SHARE:
            return None
        return max(0.0, self._bias_and_excess(yaw_rad)[1] - self.sum_other / self.n) / share

    def _bias_and_excess(self, yaw_rad: float = 0.0) -> tuple[float, float]:
        """(c, the scatter beyond the random noise, scatter - r (1 - 1/n)), per axis, m^2."""
        c = float(np.trace(self.mean_c)) / 2.0
        return c, self.scatter(yaw_rad) - (self.sum_r / self.n) * (1.0 - 1.0 / self.n)

    def tau_s(self, t_ns: np.ndarray, counts: np.ndarray | None = None,
              yaw_rad: float = 0.0) -> float:
        """This tree's correlation time (s): the tau whose predicted scatter c (1 - K) + r (1 -
        1/n) matches the observed one. inf when the scatter is within the random noise, and
        also when it exceeds all the GNSS bias could give: then the receiver's sigma or the
        other terms are too small, not the drift fast, and reading it as the shortest tau
        would average away the very bias the scatter shows is larger. ``t_ns``: the
        observation times, or the times of entries of ``counts`` observations each
        (edge.fusion.history); ``yaw_rad``: the heading correction the scatter is read at."""
        c, excess = self._bias_and_excess(yaw_rad)
        if c <= 0.0 or excess <= 0.0:
            return math.inf
        # c (1 - K(tau)) decreases with tau: the last grid tau whose prediction reaches the
        # excess, found on a coarse subgrid and then between its two neighbours (the same index
        # as a search of the whole grid, at a sixth of the cost)
        def last_above(index: np.ndarray) -> int | None:
            k = gm_average_factor(t_ns, TAU_GRID_S[index], counts)
            predicted = c * (1.0 - np.asarray(k))
            above = np.flatnonzero(predicted >= excess)
            return int(index[above[-1]]) if above.size else None

        i = last_above(_COARSE)
        if i is None:
            return math.inf
        if i < TAU_GRID_S.size - 1:
            nxt = int(_COARSE[np.searchsorted(_COARSE, i, side="right")])
            fine = last_above(np.arange(i + 1, nxt))
            i = i if fine is None else fine
        return math.inf if i == TAU_GRID_S.size - 1 else float(TAU_GRID_S[i])


def shown_bias_var(variances: Sequence[float | None]) -> float | None:
    """The GNSS-bias variance per axis (m^2) a map's trees show: the median of their
    :meth:`DriftMoments.drift_variance` (None entries: trees that do not tell), None with fewer
    than MIN_TREES_FOR_DRIFT that tell."""
    told = [v for v in variances if v is not None]
    return float(np.median(np.array(told))) if len(told) >= MIN_TREES_FOR_DRIFT else None


def unbooked_bias_var(moments: DriftMoments, shown_var: float | None) -> float:
    """The per-axis GNSS-bias variance (m^2) a tree's readings lack where they were fused with
    under 1 / UNDERSTATED_FACTOR^2 of what the map's trees show (``shown_var``; the drift
    check fuses later readings with it, not those before it took over): the difference to
    their mean stated one; 0 otherwise."""
    stated = float(np.trace(moments.mean_c)) / 2.0
    if shown_var is None or shown_var <= UNDERSTATED_FACTOR**2 * stated:
        return 0.0
    return shown_var - stated


def map_tau_s(items: Sequence[tuple[DriftMoments, np.ndarray, np.ndarray | None]],
              yaw_rad: float = 0.0) -> float:
    """The map's GNSS-bias correlation time (s): the median of the informative trees' taus
    (each item: a tree's moments, its observation times (int64 ns) and the observations at each
    time, None for one each: :meth:`DriftMoments.tau_s`, read at the heading correction
    ``yaw_rad``); inf with none."""
    taus = [m.tau_s(t, c, yaw_rad) for m, t, c in items if m.informative()]
    if not taus:
        return math.inf
    return float(np.median(np.array(taus)))
