"""Local ground height near a stem from the LiDAR points around it (site ENU metres)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GroundEstimate", "local_ground"]


@dataclass(frozen=True)
class GroundEstimate:
    """Ground height (m, site up) near one stem, its 1-sigma (m) and how many points gave it."""

    z: float
    sigma_m: float
    n_points: int


def local_ground(
    xyz: np.ndarray,
    centre_en: np.ndarray,
    stem_radius_m: float,
    *,
    inner_margin_m: float = 0.10,
    outer_radius_m: float = 1.5,
    quantile: float = 0.10,
    min_points: int = 3,
) -> GroundEstimate | None:
    """Robust ground height from the lowest points in an annulus around the stem.

    The annulus runs from stem_radius + inner_margin to outer_radius (m, horizontal, around
    centre_en) so the stem's own points are out. Ground is the `quantile` of the annulus heights
    below their median (the lower half holds the ground returns, the upper half undergrowth);
    its sigma is the robust spread (MAD) of that lower part over sqrt(n), floored at 1 cm.
    Returns None when fewer than min_points lie in the annulus.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    d = np.hypot(xyz[:, 0] - centre_en[0], xyz[:, 1] - centre_en[1])
    ring = (d > stem_radius_m + inner_margin_m) & (d < outer_radius_m)
    z = xyz[ring, 2]
    if len(z) < min_points:
        return None
    lowest = np.sort(z)[: max(min_points, int(np.ceil(len(z) * 2 * quantile)))]
    z0 = float(np.median(lowest))
    mad = 1.4826 * float(np.median(np.abs(lowest - z0)))
    sigma = max(0.01, mad / np.sqrt(len(lowest)))
    return GroundEstimate(z=z0, sigma_m=sigma, n_points=len(z))
