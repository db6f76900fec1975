"""A unit's own evidence from its tree map: the confirmed trees and the systematic share of each
tree's position and DBH variance (what the wire's sys_pos / sys_dbh carry).

Only the tree map's public state is read (``reported()``, ``view()``, ``Track.reported_floor``,
``Track.dbh_estimate``, ``Track.estimate``), so a unit publishes exactly the trees and sigmas of
its own inventory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.fusion.estimate import TreeEstimate
from edge.fusion.treemap import TreeMap


@dataclass(frozen=True)
class Evidence:
    """Own trees (site ENU) with per-tree systematic shares in [0, 1]."""

    trees: list[TreeEstimate]
    sys_pos: list[float]
    sys_dbh: list[float]


def own_evidence(tree_map: TreeMap) -> Evidence:
    """The reported trees of ``tree_map`` (as in its inventory) and their systematic shares."""
    trees: list[TreeEstimate] = []
    sys_pos: list[float] = []
    sys_dbh: list[float] = []
    reported = tree_map.reported()
    view = tree_map.view(reported)
    for track in reported:
        est = track.estimate(tree_map.config, view)
        s = track.reported_floor(tree_map.config, view)
        total_pos = float(np.trace(est.cov_en))
        total_dbh = est.sigma_dbh_cm**2
        trees.append(est)
        sys_pos.append(float(np.trace(s[:2, :2])) / total_pos if total_pos > 0 else 0.0)
        var_sys = track.dbh_estimate(tree_map.config, s, view.ovality)[2]
        sys_dbh.append(var_sys / total_dbh if total_dbh > 0 else 0.0)
    return Evidence(trees, sys_pos, sys_dbh)
