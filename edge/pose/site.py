"""The site frame: ENU metres on the tangent plane at the site origin (CONTRACT), via pymap3d."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True)
class SiteFrame:
    """``origin`` = (latitude deg, longitude deg, ellipsoidal height m), WGS84."""

    origin: tuple[float, float, float]

    def to_enu(self, lat, lon, h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geodetic (deg, deg, m) -> site (east, north, up) metres; arrays broadcast."""
        e, n, u = pymap3d.geodetic2enu(
            np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float), *self.origin
        )
        return np.asarray(e), np.asarray(n), np.asarray(u)

    def to_geodetic(self, e, n, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Site (east, north, up) metres -> geodetic (deg, deg, m); arrays broadcast."""
        lat, lon, h = pymap3d.enu2geodetic(
            np.asarray(e, float), np.asarray(n, float), np.asarray(u, float), *self.origin
        )
        return np.asarray(lat), np.asarray(lon), np.asarray(h)
