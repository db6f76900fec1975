"""Binary PCD files (PCL's format, version 0.7) of decoded scans: fields x y z intensity ring t.

x, y, z float32 metres in the LiDAR frame; intensity float32 (the Velodyne reflectivity 0-255);
ring uint16 (laser rank by elevation, bottom 0); t int64 ns since the Unix epoch (UTC) of the
point's firing (PCD TYPE I SIZE 8: time is never float32).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.velodyne import PointCloud

PCD_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("t", "<i8")]
)


def pcd_bytes(cloud: PointCloud) -> bytes:
    n = len(cloud)
    points = np.empty(n, PCD_DTYPE)
    points["x"], points["y"], points["z"] = cloud.x, cloud.y, cloud.z
    points["intensity"] = cloud.intensity
    points["ring"] = cloud.ring
    points["t"] = cloud.t_ns
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        "FIELDS x y z intensity ring t\n"
        "SIZE 4 4 4 4 2 8\n"
        "TYPE F F F F U I\n"
        "COUNT 1 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + points.tobytes()


def read_pcd(path: str | Path) -> np.ndarray:
    """Read back a file written by :func:`pcd_bytes` (structured array of PCD_DTYPE)."""
    data = Path(path).read_bytes()
    marker = b"DATA binary\n"
    end = data.index(marker) + len(marker)
    return np.frombuffer(data[end:], PCD_DTYPE)
