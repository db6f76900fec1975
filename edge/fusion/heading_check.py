"""A check of the heading from the map's own trees: a heading bias rotates every scan about the
GNSS antenna, so each stem's readings shift across the line of sight as the vehicle passes it
(ahead, abeam, behind), which no stem position explains. The check estimates that one rotation
from the trees and says when it is beyond the rig's stated heading sigma, the way
edge.pose.time_offset checks the clock: reported (report.json ``heading_check``), never applied.

Model. Observation i of tree k at position m_i (site EN m), read with the antenna at a_i, is
m_i = p_k + theta J (m_i - a_i) + e_i, J the 90 deg rotation, theta the yaw error (rad, ENU,
counter-clockwise) and e_i ~ N(0, R_i) (the observation's random covariance). Each tree's
position p_k is profiled out, so an error common to a tree's readings (a GNSS bias, a stem shape
seen alike) does not enter; what the lines of sight do not rotate cannot bias theta either (a
partial arc's centre moves along them). The estimate pools the trees' normal equations; its sigma
is the larger of the formal one and the trees' scatter (GNSS drift within a pass is not in R_i).
The heading's bias is -theta in degrees clockwise (heading = 90 deg - yaw).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from edge.measure.types import StemObservation

if TYPE_CHECKING:
    from edge.fusion.treemap import TreeMap

log = logging.getLogger(__name__)

#: J: a vector turned 90 deg counter-clockwise in the EN plane
_TURN = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass
class _TreeSums:
    """One tree's normal-equation sums: positions relative to its first reading ``ref``;
    u = J (m - a). sw = sum W, swm = sum W m, swu = sum W u, uwu = sum u'W u, uwm = sum u'W m."""

    ref: np.ndarray
    n: int = 0
    sw: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    swm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    swu: np.ndarray = field(default_factory=lambda: np.zeros(2))
    uwu: float = 0.0
    uwm: float = 0.0

    def add(self, other: _TreeSums) -> None:
        shift = other.ref - self.ref  # other's positions in this tree's frame: m + shift
        self.n += other.n
        self.sw += other.sw
        self.swm += other.swm + other.sw @ shift
        self.swu += other.swu
        self.uwu += other.uwu
        self.uwm += other.uwm + float(other.swu @ shift)

    def normal(self) -> tuple[float, float]:
        """(A, b) of this tree, its position profiled out: theta_k = b / A."""
        try:
            inv = np.linalg.inv(self.sw)
        except np.linalg.LinAlgError:
            return 0.0, 0.0
        return (self.uwu - float(self.swu @ inv @ self.swu),
                self.uwm - float(self.swu @ inv @ self.swm))


@dataclass(frozen=True)
class HeadingEstimate:
    """The heading bias (degrees, measured minus true, clockwise as headings are) and its
    1-sigma, from ``trees`` trees and ``observations`` readings."""

    bias_deg: float
    sigma_deg: float
    trees: int
    observations: int


class HeadingCheck:
    """Readings in (``add``, with the track each was fused into), the estimate out."""

    #: readings a tree needs to count, trees the estimate needs
    MIN_READINGS = 5
    MIN_TREES = 3
    #: added (in quadrature) to the statistical sigma: the estimate's error against the
    #: simulator's true bias on four 60 s RTK-fixed drives of two forests (true biases 0 to
    #: 0.6 deg; errors -0.038 to +0.008 deg, 0.03 rms, where the statistical sigma said
    #: 0.012-0.017): stem shapes and leans seen along turning lines of sight, which the
    #: readings' noise model does not hold
    SIGMA_FLOOR_DEG = 0.03
    #: a tree whose own estimate is this many (robust) sigmas off the median tree's is left out
    OUTLIER_SIGMAS = 4.0

    def __init__(self) -> None:
        self._trees: dict[int, _TreeSums] = {}
        self._alive = 0  # tracks the map held at the last prune

    def add(self, obs: StemObservation, track_id: int, antenna_en: np.ndarray) -> None:
        """One fused reading of track ``track_id``, the antenna at (E, N) m when it was read."""
        m = np.array([obs.east_m, obs.north_m])
        try:
            w = np.linalg.inv(np.asarray(obs.cov_en_random, float))
        except np.linalg.LinAlgError:
            return
        if not np.isfinite(w).all():
            return
        sums = self._trees.get(track_id)
        if sums is None:
            sums = self._trees[track_id] = _TreeSums(m.copy())
        rel = m - sums.ref
        u = _TURN @ (m - np.asarray(antenna_en, float)[:2])
        wu = w @ u
        sums.n += 1
        sums.sw += w
        sums.swm += w @ rel
        sums.swu += wu
        sums.uwu += float(u @ wu)
        sums.uwm += float(wu @ rel)

    def merged(self, keep: int, gone: int) -> None:
        """Track ``gone`` was merged into ``keep``: its readings are ``keep``'s."""
        sums = self._trees.pop(gone, None)
        if sums is None:
            return
        if keep in self._trees:
            self._trees[keep].add(sums)
        else:
            self._trees[keep] = sums

    def prune(self, tree_map: TreeMap) -> None:
        """Forget the trees ``tree_map`` no longer holds (dropped tentative tracks), whenever
        they have come to outnumber those it holds (amortised: the map is read rarely)."""
        if len(self._trees) > 2 * self._alive + 64:
            ids = {t.track_id for t in tree_map.tracks()}
            self._trees = {k: v for k, v in self._trees.items() if k in ids}
            self._alive = len(ids)

    def estimate(self, track_ids: list[int]) -> HeadingEstimate | None:
        """The estimate from the readings of ``track_ids`` (the reported trees), None with fewer
        than MIN_TREES trees of MIN_READINGS readings whose lines of sight turned."""
        normals = [(s.n, *s.normal()) for k in track_ids
                   if (s := self._trees.get(k)) is not None and s.n >= self.MIN_READINGS]
        rows = np.array([r for r in normals if r[1] > 0], float).reshape(-1, 3)
        if len(rows) < self.MIN_TREES:
            return None
        # trees far off the others are left out first (robustly: the median tree's estimate and
        # the median spread, which one wild tree cannot drag along)
        per_tree = rows[:, 2] / rows[:, 1]
        z = (per_tree - np.median(per_tree)) * np.sqrt(rows[:, 1])
        spread = max(1.4826 * float(np.median(np.abs(z))), 1.0)
        n, a, b = rows[np.abs(z) <= self.OUTLIER_SIGMAS * spread].T
        if len(a) < self.MIN_TREES:
            return None
        theta = float(b.sum() / a.sum())
        scatter = float(np.sum(a * (b / a - theta) ** 2) / (len(a) - 1))
        sigma = math.hypot(math.degrees(math.sqrt(max(scatter, 1.0) / a.sum())),
                           self.SIGMA_FLOOR_DEG)
        return HeadingEstimate(-math.degrees(theta), sigma, len(a), int(n.sum()))


def heading_report(estimate: HeadingEstimate | None, stated_sigma_deg: float | None,
                   offset_deg: float) -> dict[str, object]:
    """report.json's ``heading_check``, with a warning logged where the bias is both beyond 3
    sigma and beyond 1.96 times the rig's stated heading sigma (outside the 95 % range of the
    budget's heading term: position sigmas are then too small across the line of sight)."""
    out: dict[str, object] = {
        "sign": "add heading_bias_deg to rig [gnss] heading_offset_deg",
        "configured_heading_offset_deg": offset_deg,
        "stated_heading_sigma_deg": stated_sigma_deg,
    }
    if estimate is None:
        return out | {"heading_bias_deg": None, "reason": "too few trees seen over a turn of "
                      f"their lines of sight (needs {HeadingCheck.MIN_TREES})"}
    bias, sigma = estimate.bias_deg, estimate.sigma_deg
    significant = abs(bias) > 3 * sigma and (stated_sigma_deg is None
                                            or abs(bias) > 1.96 * stated_sigma_deg)
    if significant:
        log.warning("the trees show a heading bias of %.2f +/- %.2f deg, beyond the rig's "
                    "heading sigma (%s deg): position sigmas are too small; set rig [gnss] "
                    "heading_offset_deg = %.2f", bias, sigma, stated_sigma_deg, offset_deg + bias)
    return out | {"heading_bias_deg": round(bias, 4), "sigma_deg": round(sigma, 4),
                  "trees": estimate.trees, "observations": estimate.observations,
                  "significant": significant}
