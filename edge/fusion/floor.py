"""The systematic floor of one tree: the part of its observations' errors that more observations
do not average down (edge.fusion.track's model), kept as running sums.

Observation i's systematic error is b_i = S_i^(1/2) xi with one xi common to the tree (fully
correlated, each scan with its own size S_i), so the filter's weighted mean carries sum(w_i b_i) /
sum(w_i), of covariance M M^T with M = sum(w_i S_i^(1/2)) / sum(w_i) (symmetric square roots; for
DBH the weighted mean of the sigmas, squared), w_i = 1 / (trace of the filter's position noise /
2) for position and w_i = 1 / its DBH noise for DBH (the weights the filter gives the
observations; edge.fusion.observation.filter_noise). M M^T is at most the weighted mean of the
S_i (Jensen), to which it is equal when every scan has the same S.

Except for the stem outline's harmonics in the DBH (StemObservation.sigma_dbh_outline_cm): harmonic
k errs by sigma_k sqrt(2) cos(k (view - phi_k)) with phi_k the tree's own, unknown (uniform)
phase, so the weighted mean errs by a variance of |sum_i w_i sigma_ik exp(i k view_i)|^2 / (sum
w_i)^2: sigma_k^2 for readings from one direction, nearly nothing for readings from all around.
The DBH floor is that, one term per harmonic, plus the rest of the DBH sigma as above. On eight
simulated drives the fused DBH of the stems within 4 m of the path erred by 0.59x its sigma (rms)
with the outline taken as common, 0.96x with it averaged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from edge.fusion.observation import sqrtm_psd
from edge.measure.types import StemObservation
from edge.measure.uncertainty import SHAPE_HARMONICS


def dbh_systematic_parts(obs: StemObservation) -> tuple[float, np.ndarray]:
    """An observation's systematic DBH sigma split in two (cm): the part common to every reading
    of the tree, and the outline harmonics' as (4,) phasors sigma_k exp(i k view_azimuth) (zeros
    where the observation has none)."""
    outline = np.zeros(len(SHAPE_HARMONICS))
    outline[:len(obs.sigma_dbh_outline_cm)] = obs.sigma_dbh_outline_cm
    common = math.sqrt(max(obs.sigma_dbh_systematic_cm**2 - float(outline @ outline), 0.0))
    return common, outline * np.exp(1j * np.asarray(SHAPE_HARMONICS) * obs.view_azimuth_rad)


@dataclass
class FloorSums:
    """Sums of the observations' weights and weighted systematic square roots (module doc):
    ``w_pos`` and ``sum_pos`` (2, 2) for the position, ``w_dbh`` and ``sum_dbh`` for the DBH's
    common part, ``outline_dbh`` (4,) complex for its outline harmonics and ``outline_var_dbh``
    (4,) their weighted variances (what :meth:`outline_scatter_cm2` needs)."""

    w_pos: float = 0.0
    sum_pos: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    w_dbh: float = 0.0
    sum_dbh: float = 0.0
    outline_dbh: np.ndarray = field(
        default_factory=lambda: np.zeros(len(SHAPE_HARMONICS), complex))
    outline_var_dbh: np.ndarray = field(default_factory=lambda: np.zeros(len(SHAPE_HARMONICS)))

    def add(self, obs: StemObservation, noise: np.ndarray, systematic: np.ndarray) -> None:
        """Fold in one observation: its (3, 3) filter noise (the weights) and its (3, 3)
        systematic covariance."""
        w_pos = 1.0 / max(float(np.trace(noise[:2, :2])) / 2.0, 1e-12)
        w_dbh = 1.0 / max(float(noise[2, 2]), 1e-12)
        common, outline = dbh_systematic_parts(obs)
        self.w_pos += w_pos
        self.sum_pos = self.sum_pos + w_pos * sqrtm_psd(systematic[:2, :2])
        self.w_dbh += w_dbh
        self.sum_dbh += w_dbh * common
        self.outline_dbh = self.outline_dbh + w_dbh * outline
        self.outline_var_dbh = self.outline_var_dbh + w_dbh * np.abs(outline) ** 2

    def merge(self, other: FloorSums) -> None:
        """Pool another track's sums (the same tree)."""
        self.w_pos += other.w_pos
        self.sum_pos = self.sum_pos + other.sum_pos
        self.w_dbh += other.w_dbh
        self.sum_dbh += other.sum_dbh
        self.outline_dbh = self.outline_dbh + other.outline_dbh
        self.outline_var_dbh = self.outline_var_dbh + other.outline_var_dbh

    def covariance(self) -> np.ndarray:
        """(3, 3) floor with the GNSS bias taken as constant: M M^T, the outline's DBH share
        averaged over the view directions (module doc)."""
        s = np.zeros((3, 3))
        m = self.sum_pos / self.w_pos
        s[:2, :2] = m @ m.T
        outline = self.outline_dbh
        s[2, 2] = (self.sum_dbh**2 + float(np.vdot(outline, outline).real)) / self.w_dbh**2
        return s

    def harmonic_var_cm2(self, index: int) -> float:
        """Outline harmonic SHAPE_HARMONICS[index]'s share of the DBH floor (cm^2)."""
        if self.w_dbh <= 0:
            return 0.0
        return float(abs(self.outline_dbh[index]) ** 2) / self.w_dbh**2

    def outline_scatter_cm2(self) -> float:
        """The DBH variance (cm^2) by which the outline makes the readings scatter about their
        weighted mean, expected over the tree's unknown phases: sum over the harmonics of the
        weighted mean of sigma_k^2 less the floor's |mean phasor|^2 (what readings from one
        direction share does not scatter); 0 before any reading."""
        if self.w_dbh <= 0:
            return 0.0
        shared = np.abs(self.outline_dbh / self.w_dbh) ** 2
        return float(np.clip(self.outline_var_dbh / self.w_dbh - shared, 0.0, None).sum())
