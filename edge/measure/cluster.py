"""Selection of the stem's own points among a candidate's: the largest horizontally connected
cluster (drops saplings and undergrowth in front, mixed pixels and background behind)."""

from __future__ import annotations

import numpy as np

from edge.components import link_components

__all__ = ["main_cluster"]

#: a candidate's points are dense (a stem puts dozens within eps of each other): listing every
#: linked pair costs more than link_components' grid from about this many points (measured on
#: 1053 candidates of a recording: grid 0.35-0.55 ms at any size, pairs 0.14 ms under 100
#: points, 0.6 ms at 200-300, 21 ms over 1000)
GRID_FROM_POINTS = 200


def main_cluster(xy: np.ndarray, eps_m: float) -> np.ndarray:
    """(N,) bool mask of the largest cluster of points linked within eps_m (m, horizontal);
    on a tie, the cluster holding the lowest point index."""
    if len(xy) == 0:
        return np.zeros(0, dtype=bool)
    # components are numbered by their lowest point: argmax takes the first of equal sizes
    _, labels = link_components(np.asarray(xy, float), eps_m, grid_from_points=GRID_FROM_POINTS)
    return labels == np.bincount(labels).argmax()
