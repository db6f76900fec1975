"""A check of the heading from the map's own trees: a heading bias rotates every scan about the
GNSS antenna, so each stem's readings shift across the line of sight as the vehicle passes it
(ahead, abeam, behind), which no stem position explains. The check estimates that one rotation
from the trees, the way edge.pose.time_offset checks the clock, and reports it (report.json
``heading_check``). Where it is beyond what the rig's heading sigma covers, the tree map takes it
off its trees (edge.fusion.treemap.TreeMap.heading_correction), and the rig offset that removes
it at the source is logged.

Model. Observation i of tree k at position m_i (site EN m), read with the antenna at a_i, is
m_i = p_k + theta J (m_i - a_i) + e_i, J the 90 deg rotation, theta the yaw error (rad, ENU,
counter-clockwise) and e_i ~ N(0, R_i) (the observation's random covariance). Each tree's
position p_k is profiled out, so an error common to a tree's readings (a GNSS bias, a stem shape
seen alike) does not enter; what the lines of sight do not rotate cannot bias theta either (a
partial arc's centre moves along them). The estimate pools the trees' normal equations; its sigma
is the larger of the formal one and the trees' scatter (GNSS drift within a pass is not in R_i),
with a floor. The heading's bias is -theta in degrees clockwise (heading = 90 deg - yaw). A
tree's fused position, a weighted mean of its readings, moved by theta times the weighted mean of
its u (``HeadingSums.mean_turn``): that is what a correction takes off.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import stdtrit  # Student's t quantile (t.ppf) without importing scipy.stats

from edge.measure.types import StemObservation

if TYPE_CHECKING:
    from edge.fusion.track import Track

log = logging.getLogger(__name__)

#: J: a vector turned 90 deg counter-clockwise in the EN plane
_TURN = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass
class HeadingSums:
    """One tree's share of the heading check: the normal-equation sums of its readings, with
    positions relative to its first reading ``ref`` (site EN m) and u = J (m - a). sw = sum W,
    swm = sum W m, swu = sum W u, uwu = sum u'W u, uwm = sum u'W m (W: the inverse of a
    reading's random position covariance), all of the readings as read, before a correction;
    swtu = sum W theta_i u: what the corrections the readings were fused with (theta_i, see
    :func:`corrected`) took off. Kept by the tree's track (edge.fusion.track); ``first``
    starts them from a tree's first reading."""

    ref: np.ndarray
    n: int = 0
    sw: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    swm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    swu: np.ndarray = field(default_factory=lambda: np.zeros(2))
    uwu: float = 0.0
    uwm: float = 0.0
    swtu: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @classmethod
    def first(cls, obs: StemObservation, antenna_en: np.ndarray, yaw_rad: float = 0.0
              ) -> HeadingSums:
        sums = cls(np.array([obs.east_m, obs.north_m]))  # any nearby origin will do
        sums.add(obs, antenna_en, yaw_rad)
        return sums

    def add(self, obs: StemObservation, antenna_en: np.ndarray, yaw_rad: float = 0.0) -> None:
        """One reading as fused, the antenna at (E, N) m when it was read, ``yaw_rad`` the
        correction it was fused with (:func:`corrected`; a reading whose random covariance
        cannot be inverted is left out)."""
        try:
            w = np.linalg.inv(np.asarray(obs.cov_en_random, float))
        except np.linalg.LinAlgError:
            return
        if not np.isfinite(w).all():
            return
        m, u = as_read(obs, antenna_en, yaw_rad)
        rel = m - self.ref
        wu = w @ u
        self.n += 1
        self.sw += w
        self.swm += w @ rel
        self.swu += wu
        self.uwu += float(u @ wu)
        self.uwm += float(wu @ rel)
        self.swtu += yaw_rad * wu

    def merge(self, other: HeadingSums) -> None:
        """``other``'s readings (another track of the same tree) added to these."""
        shift = other.ref - self.ref  # other's positions in this tree's frame: m + shift
        self.n += other.n
        self.sw += other.sw
        self.swm += other.swm + other.sw @ shift
        self.swu += other.swu
        self.uwu += other.uwu
        self.uwm += other.uwm + float(other.swu @ shift)
        self.swtu += other.swtu

    def normal(self) -> tuple[float, float]:
        """(A, b) of this tree, its position profiled out: its own estimate is b / A."""
        try:
            inv = np.linalg.inv(self.sw)
        except np.linalg.LinAlgError:
            return 0.0, 0.0
        return (self.uwu - float(self.swu @ inv @ self.swu),
                self.uwm - float(self.swu @ inv @ self.swm))

    def mean_turn(self) -> np.ndarray:
        """The readings' W-weighted mean of u (2,) m: what a yaw error theta (rad) moved the
        tree's fused position by, theta times it."""
        return np.linalg.solve(self.sw, self.swu)

    def taken_off(self, yaw_rad: float) -> np.ndarray:
        """(2,) m to take off the fused position (a W-weighted mean of the readings as fused)
        for a yaw error ``yaw_rad``: what it moved the readings by, less what their corrections
        took off already."""
        return np.linalg.solve(self.sw, yaw_rad * self.swu - self.swtu)

    def retake(self, yaw_rad: float) -> None:
        """Count every reading as fused with the correction ``yaw_rad`` instead of its own
        (once the fused position has been moved by :meth:`taken_off` of it)."""
        self.swtu = yaw_rad * self.swu

    def to_array(self) -> np.ndarray:
        """Every field as 15 doubles (the store's blob)."""
        return np.concatenate([self.ref, [float(self.n)], self.sw.ravel(), self.swm, self.swu,
                               [self.uwu, self.uwm], self.swtu])

    @classmethod
    def from_array(cls, a: np.ndarray) -> HeadingSums:
        if a.shape != (15,):
            raise ValueError(f"heading sums need 15 values, got {a.size}")
        return cls(a[0:2].copy(), int(a[2]), a[3:7].reshape(2, 2).copy(), a[7:9].copy(),
                   a[9:11].copy(), float(a[11]), float(a[12]), a[13:15].copy())


def corrected(obs: StemObservation, antenna_en: np.ndarray, yaw_rad: float) -> StemObservation:
    """``obs`` with a yaw error ``yaw_rad`` taken off its position, to first order:
    m - yaw J (m - a), the antenna a at (E, N) m."""
    m = np.array([obs.east_m, obs.north_m])
    shift = yaw_rad * (_TURN @ (m - np.asarray(antenna_en, float)[:2]))
    return replace(obs, east_m=float(m[0] - shift[0]), north_m=float(m[1] - shift[1]))


def as_read(obs: StemObservation, antenna_en: np.ndarray, yaw_rad: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """The reading as read (before :func:`corrected` took ``yaw_rad`` off) and its u, (2,) m
    each: m - a = (I + yaw J) (m' - a) / (1 + yaw^2) inverts m' - a = (I - yaw J) (m - a)."""
    a = np.asarray(antenna_en, float)[:2]
    d = np.array([obs.east_m, obs.north_m]) - a
    if yaw_rad:
        d = (d + yaw_rad * (_TURN @ d)) / (1.0 + yaw_rad * yaw_rad)
    return a + d, _TURN @ d


@dataclass(frozen=True)
class HeadingEstimate:
    """The heading bias (degrees, measured minus true, clockwise as headings are) and its
    1-sigma, from ``trees`` trees and ``observations`` readings."""

    bias_deg: float
    sigma_deg: float
    trees: int
    observations: int

    @property
    def yaw_rad(self) -> float:
        """The yaw error (rad, ENU counter-clockwise) the bias turned the scans by."""
        return -math.radians(self.bias_deg)


#: readings a tree needs to count, trees the estimate needs
MIN_READINGS = 5
MIN_TREES = 3
#: added (in quadrature) to the statistical sigma: the estimate's error against the simulator's
#: true bias on four 60 s RTK-fixed drives of two forests (true biases 0 to 0.6 deg; errors
#: -0.038 to +0.008 deg, 0.03 rms, where the statistical sigma said 0.012-0.017): stem shapes
#: and leans seen along turning lines of sight, which the readings' noise model does not hold
SIGMA_FLOOR_DEG = 0.03
#: a tree whose own estimate is this many (robust) sigmas off the median tree's is left out
OUTLIER_SIGMAS = 4.0
#: the correction readings are fused with (TreeMap.heading_applied) is read anew every this
#: many batches, from the confirmed trees within this radius (m) of the antenna: the trees the
#: vehicle has just passed, a bounded number however large the map
REFRESH_BATCHES = 20
REFRESH_RADIUS_M = 50.0
#: a tree near the antenna is moved to a changed correction (Track.realign) when that moves it
#: by more than this (m)
REALIGN_MIN_M = 1e-4
#: how many sigmas that correction needs, and how many trees any correction needs
#: (correction_of): under RTK float the drift of fewer can read as a bias of degrees
APPLY_SIGMAS = 5.0
APPLY_MIN_TREES = 10


def estimate_heading(trees: list[HeadingSums]) -> HeadingEstimate | None:
    """The estimate from the trees' sums (the reported trees'), None with fewer than MIN_TREES
    trees of MIN_READINGS readings whose lines of sight turned."""
    normals = [(s.n, *s.normal()) for s in trees if s.n >= MIN_READINGS]
    rows = np.array([r for r in normals if r[1] > 0], float).reshape(-1, 3)
    if len(rows) < MIN_TREES:
        return None
    # trees far off the others are left out first (robustly: the median tree's estimate and
    # the median spread, which one wild tree cannot drag along)
    per_tree = rows[:, 2] / rows[:, 1]
    z = (per_tree - np.median(per_tree)) * np.sqrt(rows[:, 1])
    spread = max(1.4826 * float(np.median(np.abs(z))), 1.0)
    n, a, b = rows[np.abs(z) <= OUTLIER_SIGMAS * spread].T
    if len(a) < MIN_TREES:
        return None
    theta = float(b.sum() / a.sum())
    k = len(a)
    scatter = float(np.sum(a * (b / a - theta) ** 2) / (k - 1))
    # the scatter of a few trees is itself uncertain: Student's t over the normal's 1.96
    small = float(stdtrit(k - 1, 0.975)) / 1.959964
    sigma = math.hypot(small * math.degrees(math.sqrt(max(scatter, 1.0) / a.sum())),
                       SIGMA_FLOOR_DEG)
    return HeadingEstimate(-math.degrees(theta), sigma, len(a), int(n.sum()))


def heading_of(tracks: Iterable[Track]) -> HeadingEstimate | None:
    """:func:`estimate_heading` over the tracks' sums (tracks without any are passed over)."""
    return estimate_heading([t.heading for t in tracks if t.heading is not None])


def correction_of(tracks: Iterable[Track], stated_sigma_deg: float | None,
                  sigmas: float = 3.0) -> HeadingEstimate | None:
    """The heading bias the tracks' readings show where APPLY_MIN_TREES of them at least put it
    :func:`significant` at ``sigmas``, else None: what a tree map takes off (at 3 sigma from
    its trees' output, where it can still be undone; at APPLY_SIGMAS from the readings before
    they are fused)."""
    est = heading_of(tracks)
    found = est is not None and significant(est, stated_sigma_deg, sigmas, APPLY_MIN_TREES)
    return est if found else None


def applied_yaw(tracks: Iterable[Track], stated_sigma_deg: float | None, current_rad: float
                ) -> float:
    """The yaw (rad) a tree map takes off its readings before they are fused, read from the
    confirmed tracks near the vehicle: the bias where APPLY_MIN_TREES of them put it
    :func:`significant` at APPLY_SIGMAS, 0 where as many do not, and ``current_rad`` where
    fewer tell (along a stretch without trees, or once split trees are merged: a heading bias
    is the rig's, it does not go away)."""
    est = heading_of(tracks)
    if est is None or est.trees < APPLY_MIN_TREES:
        return current_rad
    return est.yaw_rad if significant(est, stated_sigma_deg, APPLY_SIGMAS) else 0.0


def significant(estimate: HeadingEstimate, stated_sigma_deg: float | None,
                sigmas: float = 3.0, min_trees: int = MIN_TREES) -> bool:
    """Whether the bias, read from ``min_trees`` trees at least, is both beyond ``sigmas``
    sigma and beyond 1.96 times the rig's stated heading sigma: outside the 95 % range of the
    budget's heading term, so that the position sigmas are too small across the line of
    sight."""
    bias = abs(estimate.bias_deg)
    return (estimate.trees >= min_trees and bias > sigmas * estimate.sigma_deg
            and (stated_sigma_deg is None or bias > 1.96 * stated_sigma_deg))


def heading_report(estimate: HeadingEstimate | None, stated_sigma_deg: float | None,
                   offset_deg: float, applied: bool) -> dict[str, object]:
    """report.json's ``heading_check``; ``applied``: the map took the bias off its trees
    (edge.fusion.treemap.TreeMap.heading_correction). A significant bias is logged as a
    warning with the rig offset that removes it."""
    out: dict[str, object] = {
        "sign": "add heading_bias_deg to rig [gnss] heading_offset_deg",
        "configured_heading_offset_deg": offset_deg,
        "stated_heading_sigma_deg": stated_sigma_deg,
        "applied": applied,
    }
    if estimate is None:
        return out | {"heading_bias_deg": None, "reason": "too few trees seen over a turn of "
                      f"their lines of sight (needs {MIN_TREES})"}
    bias, sigma = estimate.bias_deg, estimate.sigma_deg
    found = significant(estimate, stated_sigma_deg)
    if found:
        log.warning("the trees show a heading bias of %.2f +/- %.2f deg, beyond the rig's "
                    "heading sigma (%s deg)%s; set rig [gnss] heading_offset_deg = %.2f",
                    bias, sigma, stated_sigma_deg,
                    ": the map takes it off its trees" if applied
                    else ": position sigmas are too small", offset_deg + bias)
    return out | {"heading_bias_deg": round(bias, 4), "sigma_deg": round(sigma, 4),
                  "trees": estimate.trees, "observations": estimate.observations,
                  "significant": found}
