"""Synthetic multi-unit summaries for the mesh tests: a forest, units that see parts of it with a
unit-common GNSS offset plus independent per-tree errors, reported with honest covariances."""

from __future__ import annotations

import numpy as np

from edge.fusion.estimate import TreeEstimate

T0 = 1_780_304_400_000_000_000  # 2026-06-01T09:00:00Z


def forest(rng: np.random.Generator, n: int = 60) -> np.ndarray:
    """(n, 3) true east m, north m, dbh cm on a 60 x 40 m plot, stems >= 2 m apart."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([-30, -20], [30, 20])
        if all(np.hypot(*(p - q)) > 2.0 for q in pts):
            pts.append(p)
    return np.column_stack([np.array(pts), rng.uniform(12, 50, n)])


def unit_view(
    rng: np.random.Generator,
    truth: np.ndarray,
    seen: np.ndarray,
    sigma_random_m: float,
    sigma_offset_m: float,
    sigma_dbh_cm: float = 0.8,
    unit: str = "u",
) -> tuple[list[TreeEstimate], list[float], list[float], np.ndarray]:
    """Trees of ``truth[seen]`` as one unit reports them: z = s + o + e with one offset o for all
    its trees; reported covariance (sigma_random^2 + sigma_offset^2) I, systematic share
    sigma_offset^2 / total. Returns (trees, sys_pos shares, sys_dbh shares, offset)."""
    offset = rng.normal(0, sigma_offset_m, 2)
    trees, sp, sd = [], [], []
    var = sigma_random_m**2 + sigma_offset_m**2
    for j, idx in enumerate(np.flatnonzero(seen)):
        e, n, d = truth[idx]
        pos = np.array([e, n]) + offset + rng.normal(0, sigma_random_m, 2)
        cov = np.eye(2) * var
        cov.setflags(write=False)
        trees.append(TreeEstimate(
            tree_id=j + 1, east_m=float(pos[0]), north_m=float(pos[1]), cov_en=cov,
            dbh_cm=float(d + rng.normal(0, sigma_dbh_cm)), sigma_dbh_cm=sigma_dbh_cm,
            n_obs=10, based_on="circle+lidar", first_seen_ns=T0 + j * 10**9,
            last_seen_ns=T0 + (j + 5) * 10**9, units=(unit,),
        ))
        sp.append(sigma_offset_m**2 / var)
        sd.append(0.3)
    return trees, sp, sd, offset
