"""The extreme-points diameter (edge.measure.extreme) on silhouettes sampled at the VLP-16's
azimuth step, where a small or far stem's ring holds only two to four samples."""

from __future__ import annotations

import numpy as np

from edge.measure.errors import MeasureError
from edge.measure.extreme import extreme_points_diameter, footprint_half_width_m

AZ_STEP_RAD = np.radians(0.2)  # VLP-16 at 10 Hz
EXIT_M, DIVERGENCE_RAD = 0.0127, 0.003


def _rings(rng: np.random.Generator, dbh_cm: float, range_m: float, n_rings: int = 6):
    """Rings of one stem seen from the origin: each ring (its own sweep) samples the azimuth grid
    at a random phase; a sample fires within the silhouette widened by half the footprint's
    half-width per edge (MeasureConfig.footprint_widening's default), inside it on the surface,
    in the widened margin at the tangent point's range; 5 mm range noise. Site EN m."""
    r = dbh_cm / 200
    centre = np.array([range_m, 0.0])
    theta = np.arcsin(r / range_m)
    w_ang = footprint_half_width_m(range_m, EXIT_M, DIVERGENCE_RAD) / range_m
    edge = theta + 0.5 * w_ang
    xy, rings = [], []
    for k in range(n_rings):
        az = np.arange(-edge + rng.uniform(0, AZ_STEP_RAD), edge, AZ_STEP_RAD)
        b = range_m * np.cos(az)
        rho = np.where(np.abs(az) < theta,
                       b - np.sqrt(np.maximum(r**2 - (range_m * np.sin(az)) ** 2, 0.0)),
                       np.sqrt(range_m**2 - r**2))
        rho = rho + rng.normal(0, 0.005, az.size)
        xy.append(rho[:, None] * np.c_[np.cos(az), np.sin(az)])
        rings.append(np.full(az.size, k))
    return np.concatenate(xy), np.concatenate(rings), centre


def test_a_small_far_stems_rings_of_three_samples_give_an_unbiased_diameter() -> None:
    """A 10-14 cm stem at 14 m spans 2.5-3.5 azimuth steps: its rings hold two to four samples,
    and with the footprint's widening taken off, the outer two of three lie outside the central
    70 % of the silhouette. Every draw gives an estimate, unbiased over the quantisation phase
    (mean within 0.3 cm of the tape over 300 draws; keeping only the rings whose phase gave a
    fourth sample read them 2-3 cm wide, or none at all)."""
    rng = np.random.default_rng(5)
    for dbh in (10.0, 12.0, 14.0):
        est = []
        for _ in range(300):
            xy, rings, centre = _rings(rng, dbh, 14.0)
            try:
                e = extreme_points_diameter(xy, np.zeros_like(xy), rings, centre,
                                            range_sigma_m=0.005, angle_sigma_rad=0.0)
            except MeasureError:
                continue
            est.append(200 * e.radius_m)
        assert len(est) >= 295, dbh
        assert abs(np.mean(est) - dbh) < 0.3, (dbh, np.mean(est))
