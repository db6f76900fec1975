"""One-to-one matching of two point sets by horizontal distance within a radius.

Pairs closer than the radius are found with a k-d tree; each connected group of such pairs gets
its own ``linear_sum_assignment`` (the same answer as one global assignment over the whole sparse
problem, without a dense n x m matrix).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

_BIG = 1e12


def match_points(a: np.ndarray, b: np.ndarray, radius_m: float) -> list[tuple[int, int]]:
    """Sorted (index in a, index in b) pairs, one-to-one, each closer than ``radius_m``, with
    the largest number of pairs and, among those, the smallest total distance."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return []
    dist = cKDTree(a).sparse_distance_matrix(cKDTree(b), radius_m, output_type="coo_matrix")
    if dist.nnz == 0:
        return []
    rows, cols = dist.row, dist.col
    values = np.asarray(dist.data, dtype=np.float64)
    # sparse_distance_matrix drops exact zeros: find coincident points separately
    same = cKDTree(a).query_ball_tree(cKDTree(b), 0.0)
    extra = [(i, j) for i, js in enumerate(same) for j in js]
    if extra:
        er, ec = np.array(extra).T
        rows = np.concatenate([rows, er])
        cols = np.concatenate([cols, ec])
        values = np.concatenate([values, np.zeros(er.size)])
    n_a = len(a)
    graph = coo_matrix((np.ones(rows.size), (rows, n_a + cols)), shape=(n_a + len(b), n_a + len(b)))
    _, labels = connected_components(graph, directed=False)
    pair_label = labels[rows]
    order = np.argsort(pair_label, kind="stable")
    splits = np.flatnonzero(np.diff(pair_label[order])) + 1
    pairs: list[tuple[int, int]] = []
    for group in np.split(order, splits):
        g_rows, g_r = np.unique(rows[group], return_inverse=True)
        g_cols, g_c = np.unique(cols[group], return_inverse=True)
        cost = np.full((g_rows.size, g_cols.size), _BIG)
        np.minimum.at(cost, (g_r, g_c), values[group])
        r_sel, c_sel = linear_sum_assignment(cost)
        pairs += [
            (int(g_rows[r]), int(g_cols[c]))
            for r, c in zip(r_sel, c_sel, strict=True)
            if cost[r, c] < _BIG
        ]
    return sorted(pairs)
