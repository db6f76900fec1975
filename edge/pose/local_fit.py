"""A local polynomial fit of the GNSS antenna track: the vehicle's motion over the last seconds
without the fixes' epoch-to-epoch jitter.

An RTK-float (or single) fix wanders by centimetres from one epoch to the next. Scans placed with
the raw fixes then sit centimetres apart relative to each other, which blurs a stem merged from
several of them. Their *relative* positions are what merging needs, and a low-order fit of the
track over a couple of seconds gives them to about a centimetre: the vehicle moves smoothly, the
jitter does not. The fit's absolute position is no better than the fixes' (the slow part of the
error, common to the scans, stays), so it is used for relative offsets only.

Frames and units: site ENU metres (east, north), times int64 ns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackFit:
    """East/north as a polynomial of degree ``degree`` in t - ``t_ref_ns`` (s), fitted by least
    squares to fixes up to ``t_ref_ns``. ``unit_cov`` is (A^T A)^-1 of the design matrix and
    ``sigma_m`` the fixes' 1-sigma scatter about the fit per axis (m), so the fitted track's
    covariance under white fix noise is sigma_m^2 unit_cov. ``epoch_sigma_m``: the fixes' own
    epoch-to-epoch 1-sigma per axis (m), read from their second differences (robust: their
    median absolute deviation; the vehicle's motion, smooth over a tenth of a second, drops out
    of them, a steady acceleration with their median, where the fit's scatter also holds what a
    quadratic misses of a stop or a turn). ``epoch_s``: the fixes' median spacing (s)."""

    t_ref_ns: int
    coef: np.ndarray  # (degree + 1, 2), highest power first
    unit_cov: np.ndarray  # (degree + 1, degree + 1)
    sigma_m: float
    epoch_sigma_m: float = 0.0
    epoch_s: float = 0.0

    def _design(self, t_ns: np.ndarray) -> np.ndarray:
        s = (np.asarray(t_ns, np.int64) - self.t_ref_ns).astype(float) * 1e-9
        return np.vander(s, len(self.coef))

    def at(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 2) fitted antenna east/north (m) at ``t_ns`` (N,) int64."""
        return self._design(t_ns) @ self.coef

    def relative_sigma_m(self, t_ns: np.ndarray) -> float:
        """1-sigma (m, per axis, rms over ``t_ns``) of the fitted positions at ``t_ns`` about
        their mean: how far apart the fit may misplace scans taken at those times, under
        white fix noise of the fit's own scatter."""
        q = self._design(t_ns)
        q = q - q.mean(axis=0)
        var = np.einsum("ij,jk,ik->i", q, self.unit_cov, q)
        return float(self.sigma_m * np.sqrt(max(float(var.mean()), 0.0)))


def fit_track(t_ns: np.ndarray, en_m: np.ndarray, t_end_ns: int, span_s: float,
              degree: int = 2, min_fixes: int = 8,
              max_span_s: float | None = None) -> TrackFit | None:
    """Fit the fixes ``t_ns`` (N,) int64, ``en_m`` (N, 2) site east/north (m) that lie in
    [t_end - span, t_end] (only those: the same fit however many later fixes have come in).
    Where that span holds fewer than ``min_fixes`` (a slow receiver), the newest ``min_fixes``
    fixes up to t_end instead, if they lie within ``max_span_s`` (None: never). None with fewer
    than ``min_fixes`` fixes or fewer than degree + 3."""
    t_ns = np.asarray(t_ns, np.int64)
    need = max(min_fixes, degree + 3)
    lo = int(np.searchsorted(t_ns, t_end_ns - round(span_s * 1e9), side="left"))
    hi = int(np.searchsorted(t_ns, t_end_ns, side="right"))
    if hi - lo < need and max_span_s is not None and hi >= need and \
            int(t_ns[hi - need]) >= t_end_ns - round(max_span_s * 1e9):
        lo = hi - need
    n = hi - lo
    if n < need:
        return None
    s = (t_ns[lo:hi] - t_end_ns).astype(float) * 1e-9
    a = np.vander(s, degree + 1)
    y = np.asarray(en_m, float)[lo:hi, :2]
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    sigma = float(np.sqrt(np.sum(resid**2) / (2 * (n - degree - 1))))
    # white noise of sigma s gives second differences of sigma s sqrt(6) (epochs about evenly
    # spaced) about the acceleration's a dt^2; the median of |N(0, 1)| is 0.6745
    second = y[2:] - 2.0 * y[1:-1] + y[:-2]
    spread = np.abs(second - np.median(second, axis=0))
    epoch_sigma = float(np.median(spread) / (0.6745 * np.sqrt(6.0)))
    return TrackFit(int(t_end_ns), coef, np.linalg.inv(a.T @ a), sigma, epoch_sigma,
                    float(np.median(np.diff(s))))
