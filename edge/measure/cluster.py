"""Selection of the stem's own points among a candidate's: the largest horizontally connected
cluster (drops saplings and undergrowth in front, mixed pixels and background behind)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["main_cluster"]


def main_cluster(xy: np.ndarray, eps_m: float, k_neighbours: int = 12) -> np.ndarray:
    """(N,) bool mask of the largest cluster of points linked within eps_m (m, horizontal).

    Links are each point's k_neighbours nearest within eps_m, not all pairs within eps_m: on a
    stem's dense points the same components (the full pair list holds ~10^5 pairs for a window
    of merged sweeps and costs most of the time); a link is only missed where a point has
    k_neighbours others nearer than eps_m and none of them leads to the other component."""
    n = len(xy)
    if n == 0:
        return np.zeros(0, dtype=bool)
    k = min(k_neighbours, n)
    dist, idx = cKDTree(xy).query(xy, k=k, distance_upper_bound=eps_m)
    dist, idx = np.asarray(dist).reshape(n, k), np.asarray(idx).reshape(n, k)
    ok = np.isfinite(dist)
    rows = np.broadcast_to(np.arange(n)[:, None], (n, k))
    graph = coo_matrix((np.ones(int(ok.sum())), (rows[ok], idx[ok])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels == np.bincount(labels).argmax()
