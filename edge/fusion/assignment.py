"""One batch's observations to tracks: a single global assignment over the gated pairs, solved
group by group (edge.fusion.treemap's step 2)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

_BIG = 1e12


def assign(pair_obs: np.ndarray, pair_track: np.ndarray, d2: np.ndarray) -> dict[int, int]:
    """Observation index -> track id from the gated pairs (K,) and their squared Mahalanobis
    distances (K,): each observation to at most one track and vice versa, minimising the summed
    distance. Solved per connected group of pairs, the same result as one global
    ``linear_sum_assignment``."""
    rows, row_idx = np.unique(pair_obs, return_inverse=True)
    cols, col_idx = np.unique(pair_track, return_inverse=True)
    n_rows = rows.size
    graph = coo_matrix(
        (np.ones(d2.size), (row_idx, n_rows + col_idx)),
        shape=(n_rows + cols.size, n_rows + cols.size),
    )
    _, labels = connected_components(graph, directed=False)
    assigned: dict[int, int] = {}
    pair_label = labels[row_idx]
    order = np.argsort(pair_label, kind="stable")
    splits = np.flatnonzero(np.diff(pair_label[order])) + 1
    for group in np.split(order, splits):
        g_rows, g_r = np.unique(row_idx[group], return_inverse=True)
        g_cols, g_c = np.unique(col_idx[group], return_inverse=True)
        cost = np.full((g_rows.size, g_cols.size), _BIG)
        cost[g_r, g_c] = d2[group]
        r_sel, c_sel = linear_sum_assignment(cost)
        for r, c in zip(r_sel, c_sel, strict=True):
            if cost[r, c] < _BIG:
                assigned[int(rows[g_rows[r]])] = int(cols[g_cols[c]])
    return assigned
