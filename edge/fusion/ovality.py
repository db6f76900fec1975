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
direction is what the map's trees share there (:func:`view_bias`), and that part, the map's and
not the stem's, is left as the readings have it (:meth:`OvalitySums.dbh`). On the 21 simulated
drives (trees within 15 m) DBH MAE 1.19 -> 1.05 cm, the gain growing with the stems' ovality
(README, "ovality").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from edge.measure.types import StemObservation

#: :func:`view_bias` reads trees of at least this many readings, and needs this many of them
MIN_READINGS = 10
MIN_TREES = 5
#: ... iterates this many times (from 0; each step takes most of the rest), and clips each
#: tree's coefficient to +-CLIP prior sigmas (a wrong association, a stem in a shrub)
VIEW_BIAS_STEPS = 3
CLIP = 3.0
#: the prior precision of (D, alpha, beta): D's flat, the ovality's unit (module doc)
_PRIOR_PRECISION = np.diag([0.0, 1.0, 1.0])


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

    def _two_psi(self) -> float:
        """2 psi of the readings' weighted mean view direction (rad)."""
        return math.atan2(self.g[0, 2], self.g[0, 1])

    def dbh(self, view_bias: float = 0.0) -> tuple[float, float]:
        """(DBH cm, its variance cm^2): the posterior of D, the ovality marginalised out, its
        prior mean ``view_bias`` (:func:`view_bias`) along the readings' mean view direction.
        Readings that scatter about the fit beyond their noise (chi-square per degree of
        freedom phi > 1) count 1 / phi each: the prior pulls harder and the variance grows.
        The view bias is what the map's trees share, not this stem's: it stays at what it
        makes of the directions seen, as in the readings' mean."""
        two_psi = math.atan2(self.g[0, 2], self.g[0, 1])  # the mean view direction's
        prior = np.array([0.0, view_bias * math.cos(two_psi), view_bias * math.sin(two_psi)])
        rhs = np.zeros((3, 2))
        rhs[0, 1] = 1.0  # the second column solves for the covariance's first column
        rhs[:, 0] = self.h + prior
        sol = np.linalg.solve(self.g + _PRIOR_PRECISION, rhs)
        if self.n > 3:
            beta = sol[:, 0]
            chi2 = self.q - 2.0 * beta @ self.h + beta @ self.g @ beta
            phi = chi2 / (self.n - 3)
            if phi > 1.0:
                rhs[:, 0] = self.h / phi + prior
                sol = np.linalg.solve(self.g / phi + _PRIOR_PRECISION, rhs)
        seen = view_bias * math.hypot(self.g[0, 1], self.g[0, 2]) / self.g[0, 0]
        return float(sol[0, 0]) + seen, float(sol[0, 1])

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


def view_bias(trees: Sequence[OvalitySums]) -> float:
    """The ovality a map's trees share along their mean view directions (units of the prior
    sigma): the mean over those of MIN_READINGS readings of their posterior coefficient along
    it (each clipped to +-CLIP), iterated as their prior mean (empirical Bayes); 0 with fewer
    than MIN_TREES of them. The mean, not the median: oval stems' coefficients of random phase
    bunch at +-their amplitude, where a median jumps from one bunch to the other.

    A stem's ovality has its own phase, so over many trees it has no mean along the view
    direction; what the readings share is the geometry of a pass: a stem abeam is seen close,
    on a long arc, and ahead or behind far and obliquely, and whatever that does to a reading
    (the footprint, an occluder, the fit of a short arc) varies as the view direction does. On
    the 21 simulated drives each drive's trees read -0.2 to +1.1 along (over 0 on 20; across:
    about 0), which taken as ovality lowered their DBH by 0.2-0.4 cm."""
    told = [t for t in trees if t.n >= MIN_READINGS]
    if len(told) < MIN_TREES:
        return 0.0
    g = np.stack([t.g for t in told])
    h = np.stack([t.h for t in told])
    two_psi = np.arctan2(g[:, 0, 2], g[:, 0, 1])
    unit = np.stack([np.zeros(len(told)), np.cos(two_psi), np.sin(two_psi)], axis=1)
    bias = 0.0
    for _ in range(VIEW_BIAS_STEPS):
        beta = np.linalg.solve(g + _PRIOR_PRECISION, (h + bias * unit)[..., None])[..., 0]
        bias = float(np.mean(np.clip(np.einsum("ij,ij->i", beta, unit), -CLIP, CLIP)))
    return bias
