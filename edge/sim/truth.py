"""truth.csv: the simulated forest's ground truth, one row per tree (CONTRACT columns).

``east_m, north_m``: the stem centre at 1.3 m above the ground (site ENU m); ``latitude,
longitude``: that point in WGS84 degrees via pymap3d at the site origin; ``dbh_cm``: the tape
DBH; ``min_path_dist_m``: the smallest horizontal distance (m) from that point to the path the
vehicle's base origin drove during the run.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pymap3d
from scipy.spatial import cKDTree

from edge.sim.scene import Scene

TRUTH_COLUMNS = ("tree_id", "latitude", "longitude", "east_m", "north_m", "dbh_cm",
                 "min_path_dist_m")


def truth_rows(scene: Scene, path_xy: np.ndarray) -> list[dict[str, str]]:
    """Formatted rows (fixed decimals, so the file is byte-stable) for every stem; ``path_xy``
    (M, 2) site metres, densely sampled (a few cm apart)."""
    if not scene.stems:
        return []
    pos = np.array([s.position_enu for s in scene.stems])
    lat, lon, _h = pymap3d.enu2geodetic(pos[:, 0], pos[:, 1], pos[:, 2], *scene.origin_llh)
    lat, lon = np.atleast_1d(lat), np.atleast_1d(lon)
    if len(path_xy):
        dist, _ = cKDTree(path_xy).query(pos[:, :2])
    else:
        dist = np.full(len(pos), np.nan)
    return [
        {
            "tree_id": str(s.tree_id),
            "latitude": f"{lat[i]:.9f}",
            "longitude": f"{lon[i]:.9f}",
            "east_m": f"{pos[i, 0]:.4f}",
            "north_m": f"{pos[i, 1]:.4f}",
            "dbh_cm": f"{s.dbh_cm:.2f}",
            "min_path_dist_m": f"{dist[i]:.3f}",
        }
        for i, s in enumerate(scene.stems)
    ]


def write_truth_csv(path: str | Path, scene: Scene, path_xy: np.ndarray) -> int:
    """Write truth.csv; returns the number of trees."""
    rows = truth_rows(scene, path_xy)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=TRUTH_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return len(rows)
