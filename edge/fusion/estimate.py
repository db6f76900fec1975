"""What fusion reports of a tree: :class:`TreeEstimate` (one confirmed tree's estimate, the
summary the outputs and the mesh carry), :class:`TrackStatus` (a track's lifecycle state) and
:class:`MapView` (what the map's trees tell each tree's report); plain data, no filter."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from edge.fusion.heading_check import HeadingEstimate
from edge.fusion.ovality import MODEL_PRIOR, OvalityPrior


class TrackStatus(enum.Enum):
    """Lifecycle of a track."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"


@dataclass(frozen=True, eq=False)
class TreeEstimate:
    """One confirmed tree as fusion reports it.

    Frame: site ENU metres; cov_en is the (2, 2) horizontal covariance (m^2, random + systematic);
    dbh_cm and sigma_dbh_cm in centimetres (1-sigma); times int64 ns UTC; units: the unit ids that
    contributed, sorted.
    """

    tree_id: int
    east_m: float
    north_m: float
    cov_en: np.ndarray
    dbh_cm: float
    sigma_dbh_cm: float
    n_obs: int
    based_on: str
    first_seen_ns: int
    last_seen_ns: int
    units: tuple[str, ...]

    @property
    def sigma_east_m(self) -> float:
        return float(np.sqrt(self.cov_en[0, 0]))

    @property
    def sigma_north_m(self) -> float:
        return float(np.sqrt(self.cov_en[1, 1]))

    @property
    def rho_en(self) -> float:
        """Correlation of the east and north errors."""
        denom = np.sqrt(self.cov_en[0, 0] * self.cov_en[1, 1])
        return float(self.cov_en[0, 1] / denom) if denom > 0 else 0.0


@dataclass(frozen=True)
class MapView:
    """What the map's trees tell every tree's report (edge.fusion.treemap.TreeMap.view):
    ``gnss_tau_s`` the GNSS bias's correlation time (s; inf: constant), ``heading`` the
    heading bias to take off (None: none), ``ovality`` the ovality prior, and
    ``gnss_bias_var`` the per-axis GNSS-bias variance the trees show (m^2; None: not told,
    or ``drift_check`` off), ``scatter_yaw_rad`` the heading correction the readings' scatter
    is read at (TreeMap.scatter_yaw; 0: as fused). The defaults tell nothing."""

    gnss_tau_s: float = math.inf
    heading: HeadingEstimate | None = None
    ovality: OvalityPrior = MODEL_PRIOR
    gnss_bias_var: float | None = None
    scatter_yaw_rad: float = 0.0
