"""A tree's DBH with its stem's ovality fitted from the directions it was seen from.

A stem is not round: its caliper width, and a circle fitted to the arc one side shows, depend on
the view direction, as cos(2 (view - phase)) for the ovality (the outline's harmonic k = 2,
edge.measure.uncertainty). The tape DBH (girth / pi) is the outline's mean over all directions.
A pass along a strip road sees a stem 5-15 m off the path from directions 100-160 deg apart, over
which that cosine runs through most of a period: the readings' DBH trend with the view direction
shows the ovality, and taking it off leaves the direction-averaged DBH instead of the mean of the
directions the stem happened to be seen from.

Model. Reading i, from view azimuth psi_i (rad, ENU), reads
y_i = D + s_i (alpha cos 2 psi_i + beta sin 2 psi_i) + e_i, with D the tape DBH (cm, flat prior),
s_i the reading's outline sigma of k = 2 (StemObservation.sigma_dbh_outline_cm[0], cm: the prior
rms ovality through what the reading's arc makes of it), (alpha, beta) ~ N(0, I) the tree's own
ovality and phase, and e_i ~ N(0, r_i) the filter's DBH noise (edge.fusion.observation
.filter_noise). The Bayesian linear regression keeps G = sum u u^T / r and h = sum u y / r with
u = (1, s cos 2 psi, s sin 2 psi); the posterior of D is the first entry of (G + diag(0, 1, 1))^-1
h and its variance that matrix's first diagonal entry. From one direction (or s = 0) the data
cannot tell D from the ovality: the estimate is the weighted mean and its variance the random
part plus s^2, what the systematic floor (edge.fusion.floor) books for k = 2; from many it is
the mean over directions, and the variance shrinks with what the trend showed.

A pass's geometry trends alike for every stem: the prior's mean along the tree's mean view
direction is what the map's trees share there (:func:`map_prior`), and that part, the map's and
not the stem's, is left as the readings have it (:meth:`OvalitySums.dbh`). On the 21 simulated
drives (trees within 15 m) DBH MAE 1.19 -> 1.05 cm, the gain growing with the stems' ovality
(README, "ovality").

The trees also tell how widely their ovality spreads (:func:`map_prior`'s scale, their marginal
likelihood's maximum) and how well the view bias is known: the estimate keeps the unit prior,
and its variance becomes its error's under what they tell. On four drives with all the named
defects at once DBH coverage 0.928 -> 0.948; on the 21 it stays 0.978 (README, "ovality").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

from edge.measure.types import StemObservation

#: :func:`map_prior` reads trees of at least this many readings, and needs this many of them
MIN_READINGS = 10
MIN_TREES = 5
#: ... iterates this many times (from 0; each step takes most of the rest), and clips each
#: tree's coefficient to +-CLIP prior sigmas (a wrong association, a stem in a shrub)
VIEW_BIAS_STEPS = 3
CLIP = 3.0
#: :func:`map_prior`'s scale is sought within [1, MAX_SCALE] prior sigmas
MAX_SCALE = 4.0
#: the prior precision of (D, alpha, beta): D's flat, the ovality's unit (module doc)
_PRIOR_PRECISION = np.diag([0.0, 1.0, 1.0])


@dataclass(frozen=True)
class OvalityPrior:
    """What a map's trees tell of the ovality prior (:func:`map_prior`), in units of the
    outline's harmonic-2 sigma: ``along_view``, the mean of (alpha, beta) along a tree's mean
    view direction, ``along_view_var`` that mean's variance (its standard error squared), and
    ``scale``, the spread of (alpha, beta) about it. The defaults are the measurement's model as
    it stands."""

    along_view: float = 0.0
    along_view_var: float = 0.0
    scale: float = 1.0


#: the outline model's prior, as the measurement gives it
MODEL_PRIOR = OvalityPrior()


@dataclass
class OvalitySums:
    """The regression's sums (module doc) over a tree's readings: ``g`` (3, 3) = sum u u^T / r
    (1 / cm^2), ``h`` (3,) = sum u y / r (1 / cm), ``q`` = sum y^2 / r and ``n`` readings."""

    g: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    h: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q: float = 0.0
    n: int = 0

    SIZE = 11

    @classmethod
    def first(cls, obs: StemObservation, noise_var_cm2: float) -> OvalitySums:
        """The sums of one reading (:meth:`add`)."""
        sums = cls()
        sums.add(obs, noise_var_cm2)
        return sums

    def add(self, obs: StemObservation, noise_var_cm2: float) -> None:
        """Fold in one reading of filter DBH noise ``noise_var_cm2`` (cm^2, > 0)."""
        s = obs.sigma_dbh_outline_cm[0] if obs.sigma_dbh_outline_cm else 0.0
        two_psi = 2.0 * obs.view_azimuth_rad
        u = np.array([1.0, s * np.cos(two_psi), s * np.sin(two_psi)])
        w = 1.0 / max(noise_var_cm2, 1e-12)
        self.g = self.g + w * np.outer(u, u)
        self.h = self.h + w * obs.dbh_cm * u
        self.q += w * obs.dbh_cm**2
        self.n += 1

    def merge(self, other: OvalitySums) -> None:
        """Pool another track's sums (the same tree)."""
        self.g = self.g + other.g
        self.h = self.h + other.h
        self.q += other.q
        self.n += other.n

    def dbh(self, prior: OvalityPrior = MODEL_PRIOR) -> tuple[float, float]:
        """(DBH cm, its variance cm^2): the posterior of D, the ovality marginalised out, its
        prior mean ``prior.along_view`` along the readings' mean view direction. Readings that
        scatter about the fit beyond their noise (chi-square per degree of freedom phi > 1)
        count 1 / phi each: the prior pulls harder and the variance grows. The view bias is
        what the map's trees share, not this stem's: it stays at what it makes of the
        directions seen, as in the readings' mean.

        The estimate keeps the unit prior; its variance is its mean square error where the
        stems' ovality spreads by ``prior.scale`` instead: with w = A^-1 e_1 (A the posterior
        precision) the error is -w^T diag(0, 1, 1) theta + w^T noise, so the variance grows by
        (scale^2 - 1)(w_1^2 + w_2^2); and the view bias's own variance enters through the
        estimate's derivative by it."""
        g, h, unit = self._weighted(prior.along_view)
        rhs = np.column_stack([h + prior.along_view * unit, [1.0, 0.0, 0.0]])  # 2nd: A^-1 e_1
        sol = np.linalg.solve(g + _PRIOR_PRECISION, rhs)
        w = sol[:, 1]
        seen = math.hypot(self.g[0, 1], self.g[0, 2]) / self.g[0, 0]
        var = (float(w[0]) + (prior.scale**2 - 1.0) * float(w[1] ** 2 + w[2] ** 2)
               + prior.along_view_var * float(w @ unit + seen) ** 2)
        return float(sol[0, 0]) + prior.along_view * seen, var

    def _weighted(self, along_view: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G / phi, h / phi, the unit vector of (D, alpha, beta) along the readings' mean view
        direction) for :meth:`dbh`."""
        two_psi = math.atan2(self.g[0, 2], self.g[0, 1])
        unit = np.array([0.0, math.cos(two_psi), math.sin(two_psi)])
        if self.n <= 3:
            return self.g, self.h, unit
        beta = np.linalg.solve(self.g + _PRIOR_PRECISION, self.h + along_view * unit)
        phi = (self.q - 2.0 * beta @ self.h + beta @ self.g @ beta) / (self.n - 3)
        if phi <= 1.0:
            return self.g, self.h, unit
        return self.g / phi, self.h / phi, unit

    def to_array(self) -> np.ndarray:
        """SIZE float64 values (for a store): g's upper triangle, h, q, n."""
        return np.concatenate([self.g[np.triu_indices(3)], self.h, [self.q, self.n]]
                              ).astype(np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray) -> OvalitySums:
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (cls.SIZE,):
            raise ValueError(f"ovality sums need {cls.SIZE} values, got shape {a.shape}")
        g = np.zeros((3, 3))
        g[np.triu_indices(3)] = a[:6]
        g = g + np.triu(g, 1).T
        return cls(g, a[6:9].copy(), float(a[9]), int(a[10]))


def map_prior(trees: Sequence[OvalitySums], fit_scale: bool = True) -> OvalityPrior:
    """The ovality prior a map's trees tell (empirical Bayes over those of MIN_READINGS
    readings; the model's own with fewer than MIN_TREES of them).

    ``along_view``: the mean of their posterior coefficients along their mean view directions
    (each clipped to +-CLIP), iterated as their prior mean. The mean, not the median: oval
    stems' coefficients of random phase bunch at +-their amplitude, where a median jumps from
    one bunch to the other. A stem's ovality has its own phase, so over many trees it has no
    mean along the view direction; what the readings share is the geometry of a pass: a stem
    abeam is seen close, on a long arc, and ahead or behind far and obliquely, and whatever
    that does to a reading (the footprint, an occluder, the fit of a short arc) varies as the
    view direction does. On the 21 simulated drives each drive's trees read -0.2 to +1.1 along
    (over 0 on 20; across: about 0), which taken as ovality lowered their DBH by 0.2-0.4 cm.

    ``scale``: the spread of (alpha, beta) about that mean that maximises the trees' marginal
    likelihood, within [1, MAX_SCALE]: the stems more oval than the outline model says, or
    something else that trends with the view (a shrub hiding one side from some directions),
    widen the fit's variance (:meth:`OvalitySums.dbh`); never narrower than the model. 1 unless
    ``fit_scale``."""
    told = [t for t in trees if t.n >= MIN_READINGS]
    if len(told) < MIN_TREES:
        return MODEL_PRIOR
    g = np.stack([t.g for t in told])
    h = np.stack([t.h for t in told])
    two_psi = np.arctan2(g[:, 0, 2], g[:, 0, 1])
    unit = np.stack([np.zeros(len(told)), np.cos(two_psi), np.sin(two_psi)], axis=1)
    bias = 0.0
    for step in range(VIEW_BIAS_STEPS):
        beta = _solve(g + _PRIOR_PRECISION, h + bias * unit)
        along = np.clip(np.einsum("ij,ij->i", beta, unit), -CLIP, CLIP)
        if step == 0:
            spread = float(np.var(along, ddof=1)) / len(told)
        bias = float(np.mean(along))
    # each step adds the trees' mean pull rho of the prior mean: bias = mean(first) sum rho^k
    rho = float(np.mean(np.einsum("ij,ij->i", unit, _solve(g + _PRIOR_PRECISION, unit))))
    bias_var = spread * sum(rho**k for k in range(VIEW_BIAS_STEPS)) ** 2
    if not fit_scale:
        return OvalityPrior(bias, bias_var)
    mean = bias * unit
    beta = _solve(g + _PRIOR_PRECISION, h + mean)
    chi2 = (np.array([t.q for t in told]) - 2.0 * np.einsum("ij,ij->i", beta, h)
            + np.einsum("ij,ijk,ik->i", beta, g, beta))
    phi = np.maximum(chi2 / (np.array([t.n for t in told]) - 3.0), 1.0)
    g, h = g / phi[:, None, None], h / phi[:, None]

    def minus_log_evidence(scale: float) -> float:
        a = g + _PRIOR_PRECISION / scale**2
        b = h + mean / scale**2
        logdet = np.linalg.slogdet(a)[1]
        quad = np.einsum("ij,ij->i", b, _solve(a, b))
        return float(np.sum(0.5 * (logdet - quad + bias**2 / scale**2) + 2.0 * math.log(scale)))

    best = scipy.optimize.minimize_scalar(minus_log_evidence, bounds=(1.0, MAX_SCALE),
                                          method="bounded", options={"xatol": 1e-3})
    # the model's unless the trees prefer a wider spread (not where they cannot tell: s = 0)
    scale = float(best.x) if best.fun < minus_log_evidence(1.0) else 1.0
    return OvalityPrior(bias, bias_var, scale)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-tree solves: (N, 3, 3) by (N, 3) -> (N, 3)."""
    return np.linalg.solve(a, b[..., None])[..., 0]
