"""Connected components of points linked within a distance: the stem finder's clusters of a
breast-height slice (edge.perception.lidar_stems) and a candidate's own stem points
(edge.measure.cluster). Coordinates (N, 2) m in any horizontal frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["GRID_FROM_POINTS", "connected_labels", "link_components"]

#: below this many points, listing every linked pair is cheaper than the grid of
#: link_components on the stem finder's slices (points spread over a window)
GRID_FROM_POINTS = 2000


def connected_labels(n: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of n nodes linked by ``pairs`` (M, 2): (count, (n,) labels), the
    labels numbered by each component's lowest node, as scipy's connected_components gives them
    for the undirected graph. Vectorised union-find (hooks to the lower root, then pointer
    jumping), without building a sparse matrix (whose checks cost more than the search here)."""
    parent = np.arange(n)
    pairs = np.asarray(pairs).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    while len(i):
        pi, pj = parent[i], parent[j]
        differ = pi != pj  # pairs already joined drop out
        i, j, pi, pj = i[differ], j[differ], pi[differ], pj[differ]
        if len(i):
            np.minimum.at(parent, np.maximum(pi, pj), np.minimum(pi, pj))
            while True:
                up = parent[parent]
                if np.array_equal(up, parent):
                    break
                parent = up
    # every node points at its component's lowest node, a root (parent[k] == k): labels are
    # the roots' ranks, as np.unique(parent, return_inverse=True) gives them, without a sort
    rank = np.cumsum(parent == np.arange(n)) - 1
    return int(rank[-1]) + 1 if n else 0, rank[parent]


def link_components(xy: np.ndarray, link_m: float, *, grid_from_points: int = GRID_FROM_POINTS
                    ) -> tuple[int, np.ndarray]:
    """Connected components of points (N, 2) (m) linked where at most ``link_m`` apart, as
    ``connected_labels(N, cKDTree(xy).query_pairs(link_m))`` gives them (which it is, for fewer
    than ``grid_from_points`` points).

    A dense slice (a stem near the sensor puts a hundred points within ``link_m`` of each)
    would list millions of pairs; instead, on a grid of ``link_m / 3`` cells, points in one
    cell or in 8-adjacent cells are less than 0.95 ``link_m`` apart, so such cells are joined
    outright (into groups). Two groups can only be linked by points in cells 2-4 cells apart (5
    or more are over 1.3 ``link_m`` apart): only the points of such border cells are paired."""
    n = len(xy)
    if n < grid_from_points:
        return connected_labels(n, cKDTree(xy).query_pairs(link_m, output_type="ndarray"))
    size, reach = link_m / 3, 4  # cell (m); how far (cells) a link can reach
    ci = np.floor(xy[:, 0] / size).astype(np.int64)
    cj = np.floor(xy[:, 1] / size).astype(np.int64)
    width = int(cj.max() - cj.min()) + 1 + 2 * reach  # no offset within reach aliases
    cells, inverse = np.unique((ci - ci.min()) * width + (cj - cj.min()), return_inverse=True)

    def present(offsets: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """(cell, other cell) index pairs at these (di, dj) offsets where both have points."""
        target = (cells[:, None] + np.array([di * width + dj for di, dj in offsets])).ravel()
        pos = np.minimum(np.searchsorted(cells, target), len(cells) - 1)
        hit = np.flatnonzero(cells[pos] == target)
        return hit // len(offsets), pos[hit]

    half = [(di, dj) for di in range(reach + 1) for dj in range(-reach, reach + 1)
            if (di, dj) > (0, 0)]  # one of each pair of opposite offsets
    adjacent = [o for o in half if max(abs(o[0]), abs(o[1])) == 1]
    _, group = connected_labels(len(cells), np.stack(present(adjacent), axis=1))
    a, b = present([o for o in half if max(abs(o[0]), abs(o[1])) > 1])
    apart = group[a] != group[b]
    border = np.zeros(len(cells), bool)
    border[a[apart]] = border[b[apart]] = True
    at = np.flatnonzero(border[inverse])  # points in border cells
    pairs = cKDTree(xy[at]).query_pairs(link_m, output_type="ndarray")
    ga, gb = group[inverse[at[pairs[:, 0]]]], group[inverse[at[pairs[:, 1]]]]
    joined = ga != gb
    count, merged = connected_labels(int(group.max()) + 1,
                                     np.stack([ga[joined], gb[joined]], axis=1))
    component = merged[group[inverse]]
    # renumbered by each component's lowest point, as connected_labels numbers them
    _, lowest = np.unique(component, return_index=True)
    rank = np.empty(count, np.int64)
    rank[np.argsort(lowest)] = np.arange(count)
    return count, rank[component]
