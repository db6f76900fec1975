"""Which points hide which ring of a stem: the occluders the extreme-points diameter checks a
ring's silhouette edges against (edge.measure.extreme).

The candidate's own points that are not the stem's lie within a hand's width of it, at the
stem's heights: each may hide any ring. The window's points further in front
(edge.perception.occluders, StemPoints.occluders) hide only the ring of their own sweep and
laser: a point metres in front of a stem at 1.9 m height is on a beam that passes the stem far
higher up. Frame: site ENU m; elevations rad.
"""

from __future__ import annotations

import numpy as np

from edge.measure.arrays import group_medians
from edge.measure.types import Occluders

__all__ = ["beam_elevation", "occluder_rings", "ring_occluders"]


def beam_elevation(xyz: np.ndarray, sensor_xyz: np.ndarray) -> np.ndarray:
    """(N,) the elevation (rad) of each point (N, 3) seen from its sensor position (N, 3)."""
    v = xyz - sensor_xyz
    return np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1]))


def occluder_rings(rings: np.ndarray, elevation_rad: np.ndarray, sweep: np.ndarray,
                   occ_elevation_rad: np.ndarray, occ_sweep: np.ndarray,
                   gap_rad: float = 0.0044) -> np.ndarray:
    """(M,) the ring (ring_labels of the stem's points: ``rings``, their ``elevation_rad`` and
    ``sweep``, (N,)) each of M occluders was fired on: the same sweep and an elevation within
    ``gap_rad`` of the ring's median; -1 where no ring of the stem is on its laser."""
    out = np.full(len(occ_elevation_rad), -1, dtype=np.int64)
    if not len(rings) or not len(out):
        return out
    ids, med = group_medians(rings, elevation_rad)
    ring_sweep = np.zeros(int(rings.max()) + 1, dtype=np.int64)
    ring_sweep[rings] = sweep
    same = ((ring_sweep[ids][None, :] == np.asarray(occ_sweep)[:, None])
            & (np.abs(med[None, :] - np.asarray(occ_elevation_rad)[:, None]) < gap_rad))
    hit = same.any(axis=1)
    out[hit] = ids[np.argmax(same[hit], axis=1)]
    return out


def ring_occluders(near_xy: np.ndarray, rings: np.ndarray, xyz: np.ndarray,
                   sensor_xyz: np.ndarray, sweep: np.ndarray, window: Occluders | None,
                   gap_rad: float = 0.0044) -> tuple[np.ndarray, np.ndarray]:
    """The extreme points' occluders of a stem whose points (N, 3) fired from ``sensor_xyz``
    (N, 3) in ``sweep`` (N,) carry ``rings`` (N,): (xy (M, 2), the ring each hides (M,)). The
    candidate's own points that are not the stem's, ``near_xy``, hide any ring (-1); the
    window's points in front of it, ``window``, each the ring of its own sweep and laser
    (occluder_rings), and none where it is on none of the stem's rings."""
    ring = np.full(len(near_xy), -1, dtype=np.int64)
    if window is None or not len(window.xy):
        return near_xy, ring
    on = occluder_rings(rings, beam_elevation(xyz, sensor_xyz), sweep, window.elevation_rad,
                        window.sweep, gap_rad)
    return (np.concatenate([near_xy, np.asarray(window.xy, np.float64)[on >= 0]]),
            np.concatenate([ring, on[on >= 0]]))
