"""inventory.geojson: the inventory as an RFC 7946 FeatureCollection, for QGIS and friends.

One Point feature per tree at [longitude, latitude] (WGS84, the RFC's only CRS, no ``crs``
member) with ``kind = "tree"`` and the inventory's columns as properties; optionally one Polygon
feature per tree (``kind = "ellipse95"``) tracing its 95 % position ellipse (squared Mahalanobis
distance 5.991 for 2 dof), a closed counter-clockwise ring as the RFC's right-hand rule asks.
Properties hold the same rounded values as inventory.csv, so the two files agree.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from edge.outputs.inventory import InventoryRow, Origin, format_row, write_text_atomic

#: chi-square 0.95 quantile for 2 dof: the 95 % ellipse's squared Mahalanobis radius
CHI2_95_2DOF = 5.991464547107979
ELLIPSE_VERTICES = 48


def _properties(row: InventoryRow) -> dict[str, Any]:
    f = format_row(row)
    return {
        "kind": "tree",
        "tree_id": row.tree_id,
        "east_m": float(f[3]),
        "north_m": float(f[4]),
        "sigma_east_m": float(f[5]),
        "sigma_north_m": float(f[6]),
        "rho_en": float(f[7]),
        "dbh_cm": float(f[8]),
        "sigma_dbh_cm": float(f[9]),
        "n_obs": row.n_obs,
        "based_on": row.based_on,
        "first_seen": f[12],
        "last_seen": f[13],
        "units": f[14],
    }


def ellipse_ring_enu(row: InventoryRow, vertices: int = ELLIPSE_VERTICES) -> np.ndarray:
    """(vertices + 1, 2) east/north (m) of the 95 % ellipse, counter-clockwise, closed."""
    cov = row.cov_en + np.eye(2) * 1e-12
    lower = np.linalg.cholesky(cov)  # positive diagonal: keeps the orientation
    theta = np.linspace(0.0, 2.0 * np.pi, vertices, endpoint=False)
    unit = np.stack([np.cos(theta), np.sin(theta)])
    ring = (lower @ unit).T * np.sqrt(CHI2_95_2DOF) + [row.east_m, row.north_m]
    return np.vstack([ring, ring[:1]])


def feature_collection(
    rows: Sequence[InventoryRow], origin: Origin, *, ellipses: bool = True
) -> dict[str, Any]:
    """The FeatureCollection as a dict (trees first, then ellipses, each sorted by tree_id)."""
    ordered = sorted(rows, key=lambda r: r.tree_id)
    features: list[dict[str, Any]] = [
        {
            "type": "Feature",
            "id": row.tree_id,
            "geometry": {
                "type": "Point",
                "coordinates": [round(row.longitude, 8), round(row.latitude, 8)],
            },
            "properties": _properties(row),
        }
        for row in ordered
    ]
    if ellipses and ordered:
        # every ring's vertices in one geodetic conversion (pymap3d is elementwise)
        rings = np.stack([ellipse_ring_enu(row) for row in ordered])  # (trees, vertices + 1, 2)
        lat, lon, _ = pymap3d.enu2geodetic(rings[..., 0], rings[..., 1],
                                           np.zeros(rings.shape[:2]), *origin)
        for row, ring_lon, ring_lat in zip(ordered, lon.tolist(), lat.tolist(), strict=True):
            coords = [[round(a, 9), round(b, 9)] for a, b in zip(ring_lon, ring_lat, strict=True)]
            coords[-1] = coords[0]
            features.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "Polygon", "coordinates": [coords]},
                    "properties": {"kind": "ellipse95", "tree_id": row.tree_id},
                }
            )
    return {"type": "FeatureCollection", "features": features}


def write_geojson(
    path: str | Path, rows: Sequence[InventoryRow], origin: Origin, *, ellipses: bool = True
) -> None:
    """Write inventory.geojson atomically."""
    collection = feature_collection(rows, origin, ellipses=ellipses)
    write_text_atomic(path, json.dumps(collection, separators=(",", ":")) + "\n")
