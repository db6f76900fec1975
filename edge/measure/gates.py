"""Quality gates of a stem section fit; each returns None (pass) or its reason name.

Reason names (the Rejection.reason vocabulary):
- too_few_points: fewer points in the breast-height band than needed for a fit
- no_ground: no ground height known and none measurable around the stem
- fit_failed: the circle fit did not converge or degenerated
- arc_coverage: the inliers span too small an angle seen from the centre
- sector_occupancy: too few angular sectors around the centre hold an inlier
- inner_circle: points lie inside the fitted circle (the inside of a stem is empty)
- radius_plausibility: DBH outside the plausible range
- slice_agreement: the neighbouring slices disagree beyond their uncertainty
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.special import chdtri  # chi-square quantile; scipy.stats is a heavy import

from edge.measure.types import Rejection, StemObservation

__all__ = [
    "REASONS",
    "GateCounts",
    "arc_coverage",
    "arc_degrees",
    "inner_circle",
    "radius_plausibility",
    "sector_occupancy",
    "slice_agreement",
    "too_few_points",
]

log = logging.getLogger(__name__)

REASONS = (
    "too_few_points",
    "no_ground",
    "fit_failed",
    "arc_coverage",
    "sector_occupancy",
    "inner_circle",
    "radius_plausibility",
    "slice_agreement",
)


def arc_degrees(xy: np.ndarray, centre: np.ndarray) -> float:
    """Angular coverage (deg) of points around centre: 360 minus the largest empty gap."""
    if len(xy) < 2:
        return 0.0
    ang = np.sort(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    ring = np.concatenate([ang, [ang[0] + 2 * np.pi]])
    gaps = ring[1:] - ring[:-1]  # np.diff's subtraction
    return float(np.degrees(2 * np.pi - gaps.max()))


def too_few_points(n: int, minimum: int) -> str | None:
    return "too_few_points" if n < minimum else None


def arc_coverage(arc_deg: float, min_arc_deg: float) -> str | None:
    return "arc_coverage" if arc_deg < min_arc_deg else None


def sector_occupancy(
    xy: np.ndarray, centre: np.ndarray, sector_deg: float, min_sectors: int
) -> str | None:
    """Fails when fewer than min_sectors sectors of sector_deg (seen from centre) hold a point."""
    ang = np.degrees(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0])) % 360.0
    occupied = len(set((ang // sector_deg).astype(int).tolist()))
    return "sector_occupancy" if occupied < min_sectors else None


def inner_circle(
    xy: np.ndarray, centre: np.ndarray, radius: float, frac: float, max_frac_points: float
) -> str | None:
    """Fails when more than max_frac_points of the points lie within frac x radius of the centre
    (a wrong circle, e.g. one fitted across two stems or through clutter)."""
    d = np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1])
    return "inner_circle" if np.mean(d < frac * radius) > max_frac_points else None


def radius_plausibility(dbh_cm: float, min_cm: float, max_cm: float) -> str | None:
    return "radius_plausibility" if not (min_cm <= dbh_cm <= max_cm) else None


def slice_agreement(
    dbh_cm: np.ndarray, sigma_cm: np.ndarray, alpha: float
) -> str | None:
    """Chi-square test that the slice diameters (cm) agree within their 1-sigmas (cm); fails
    with false-rejection probability alpha. Needs at least two slices, else passes."""
    d = np.asarray(dbh_cm, float)
    s = np.asarray(sigma_cm, float)
    if len(d) < 2:
        return None
    w = 1 / s**2
    m = (w * d).sum() / w.sum()
    stat = float((w * (d - m) ** 2).sum())
    return "slice_agreement" if stat > chdtri(len(d) - 1, alpha) else None


@dataclass
class GateCounts:
    """Counts of measure_stem outcomes: observations and rejections by reason (logged)."""

    observations: int = 0
    rejections: Counter = field(default_factory=Counter)

    def record(self, result: StemObservation | Rejection) -> StemObservation | Rejection:
        """Count one result and return it unchanged."""
        if isinstance(result, Rejection):
            self.rejections[result.reason] += 1
            log.debug("stem rejected: %s %s", result.reason, result.detail)
        else:
            self.observations += 1
        return result

    def as_dict(self) -> dict[str, int]:
        return {"observations": self.observations, **{r: self.rejections[r] for r in REASONS}}
