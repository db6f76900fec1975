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
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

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
    reading's random position covariance). Kept by the tree's track (edge.fusion.track)."""

    ref: np.ndarray
    n: int = 0
    sw: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    swm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    swu: np.ndarray = field(default_factory=lambda: np.zeros(2))
    uwu: float = 0.0
    uwm: float = 0.0

    @classmethod
    def first(cls, obs: StemObservation, antenna_en: np.ndarray) -> HeadingSums:
        sums = cls(np.array([obs.east_m, obs.north_m]))
        sums.add(obs, antenna_en)
        return sums

    def add(self, obs: StemObservation, antenna_en: np.ndarray) -> None:
        """One reading, the antenna at (E, N) m when it was read (a reading whose random
        covariance cannot be inverted is left out)."""
        try:
            w = np.linalg.inv(np.asarray(obs.cov_en_random, float))
        except np.linalg.LinAlgError:
            return
        if not np.isfinite(w).all():
            return
        m = np.array([obs.east_m, obs.north_m])
        rel = m - self.ref
        u = _TURN @ (m - np.asarray(antenna_en, float)[:2])
        wu = w @ u
        self.n += 1
        self.sw += w
        self.swm += w @ rel
        self.swu += wu
        self.uwu += float(u @ wu)
        self.uwm += float(wu @ rel)

    def merge(self, other: HeadingSums) -> None:
        """``other``'s readings (another track of the same tree) added to these."""
        shift = other.ref - self.ref  # other's positions in this tree's frame: m + shift
        self.n += other.n
        self.sw += other.sw
        self.swm += other.swm + other.sw @ shift
        self.swu += other.swu
        self.uwu += other.uwu
        self.uwm += other.uwm + float(other.swu @ shift)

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

    def to_array(self) -> np.ndarray:
        """Every field as 13 doubles (the store's blob)."""
        return np.concatenate([self.ref, [float(self.n)], self.sw.ravel(), self.swm, self.swu,
                               [self.uwu, self.uwm]])

    @classmethod
    def from_array(cls, a: np.ndarray) -> HeadingSums:
        if a.shape != (13,):
            raise ValueError(f"heading sums need 13 values, got {a.size}")
        return cls(a[0:2].copy(), int(a[2]), a[3:7].reshape(2, 2).copy(), a[7:9].copy(),
                   a[9:11].copy(), float(a[11]), float(a[12]))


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
    scatter = float(np.sum(a * (b / a - theta) ** 2) / (len(a) - 1))
    sigma = math.hypot(math.degrees(math.sqrt(max(scatter, 1.0) / a.sum())), SIGMA_FLOOR_DEG)
    return HeadingEstimate(-math.degrees(theta), sigma, len(a), int(n.sum()))


def heading_of(tracks: Iterable[Track]) -> HeadingEstimate | None:
    """:func:`estimate_heading` over the tracks' sums (tracks without any are passed over)."""
    return estimate_heading([t.heading for t in tracks if t.heading is not None])


def significant(estimate: HeadingEstimate, stated_sigma_deg: float | None) -> bool:
    """Whether the bias is both beyond 3 sigma and beyond 1.96 times the rig's stated heading
    sigma: outside the 95 % range of the budget's heading term, so that the position sigmas
    are too small across the line of sight."""
    bias = abs(estimate.bias_deg)
    return bias > 3 * estimate.sigma_deg and (stated_sigma_deg is None
                                              or bias > 1.96 * stated_sigma_deg)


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
