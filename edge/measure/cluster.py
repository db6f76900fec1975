"""Selection of the stem's own points among a candidate's: the largest horizontally connected
cluster (drops saplings and undergrowth in front, mixed pixels and background behind)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["main_cluster"]


def main_cluster(xy: np.ndarray, eps_m: float) -> np.ndarray:
    """(N,) bool mask of the largest cluster of points linked within eps_m (m, horizontal)."""
    n = len(xy)
    if n == 0:
        return np.zeros(0, dtype=bool)
    pairs = cKDTree(xy).query_pairs(eps_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels == np.bincount(labels).argmax()
