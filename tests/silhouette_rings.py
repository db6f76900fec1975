"""Rings of one stem's silhouette sampled at the VLP-16's azimuth step, for the extreme-points
diameter's tests (tests/test_measure_extreme.py), and the table of its mean error by stem size
and range in the README ("Small and far stems' silhouettes").

Usage (from the repository root, in the venv)::

    python tests/silhouette_rings.py     # about 5 s

Not a test (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import numpy as np
from measure_synth import ray_circle

from edge.measure.errors import MeasureError
from edge.measure.extreme import extreme_points_diameter, footprint_half_width_m

AZ_STEP_RAD = np.radians(0.2)  # VLP-16 at 10 Hz
EXIT_M, DIVERGENCE_RAD = 0.0127, 0.003  # the datasheet's beam, as MeasureConfig's defaults


def silhouette_rings(rng: np.random.Generator, dbh_cm: float, range_m: float, n_rings: int = 6
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy (N, 2), ring labels (N,), the stem centre (2,)) of a round stem seen from the origin,
    site EN m: each ring (its own sweep) samples the azimuth grid at a random phase; a sample
    fires within the silhouette widened by half the footprint's half-width per edge
    (MeasureConfig.footprint_widening's default), inside it on the surface, in the widened
    margin at the tangent point's range; 5 mm range noise."""
    r = dbh_cm / 200
    centre = np.array([range_m, 0.0])
    theta = np.arcsin(r / range_m)
    w_ang = footprint_half_width_m(range_m, EXIT_M, DIVERGENCE_RAD) / range_m
    edge = theta + 0.5 * w_ang
    xy, rings = [], []
    for k in range(n_rings):
        az = np.arange(-edge + rng.uniform(0, AZ_STEP_RAD), edge, AZ_STEP_RAD)
        dirs = np.c_[np.cos(az), np.sin(az)]
        rho = ray_circle(np.zeros(2), dirs, centre, r)
        rho = np.where(np.isfinite(rho), rho, np.sqrt(range_m**2 - r**2))  # the widened margin
        xy.append((rho + rng.normal(0, 0.005, az.size))[:, None] * dirs)
        rings.append(np.full(az.size, k))
    return np.concatenate(xy), np.concatenate(rings), centre


def extreme_dbh_cm(dbh_cm: float, range_m: float, draws: int, seed: int = 5) -> np.ndarray:
    """The extreme-points DBH (cm) of ``draws`` draws of silhouette_rings (those that give one)."""
    rng = np.random.default_rng(seed)
    est = []
    for _ in range(draws):
        xy, rings, centre = silhouette_rings(rng, dbh_cm, range_m)
        try:
            e = extreme_points_diameter(xy, np.zeros_like(xy), rings, centre,
                                        range_sigma_m=0.005, angle_sigma_rad=0.0)
        except MeasureError:
            continue
        est.append(200 * e.radius_m)
    return np.array(est)


def main() -> None:
    print("range  true DBH  estimates  mean error (cm)")
    for range_m, dbh in ((14.0, 8.0), (14.0, 12.0), (14.0, 14.0), (18.0, 14.0), (18.0, 18.0),
                         (18.0, 25.0)):
        est = extreme_dbh_cm(dbh, range_m, 300)
        err = f"{est.mean() - dbh:+.2f}" if len(est) else "-"
        print(f"{range_m:4.0f} m  {dbh:5.0f} cm  {len(est):5d}      {err}")


if __name__ == "__main__":
    main()
