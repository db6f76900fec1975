"""Selection of the stem's own points among a candidate's: the largest horizontally connected
cluster (drops saplings and undergrowth in front, mixed pixels and background behind)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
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
    _, idx = cKDTree(xy).query(xy, k=k, distance_upper_bound=eps_m)
    idx = np.asarray(idx).reshape(n, k)
    # row i of the link graph holds point i's k neighbours, in CSR form directly: a missing one
    # (none within eps_m, index n) becomes a link of i to itself, which joins nothing; int32
    # indices, those connected_components works on (no conversion inside it)
    cols = np.where(idx < n, idx, np.arange(n)[:, None]).astype(np.int32).ravel()
    indptr = np.arange(0, n * k + 1, k, dtype=np.int32)
    graph = csr_matrix((np.ones(n * k), cols, indptr), shape=(n, n))
    # components are labelled in order of their lowest point index: the same whatever the order
    # of the links
    _, labels = connected_components(graph, directed=False)
    return labels == np.bincount(labels).argmax()
