"""Per-tree fusion: observations of one stem become one tree with an honest estimate.

- :mod:`edge.fusion.config`: :class:`FusionConfig`, the ``[fusion]`` section of the config.
- :mod:`edge.fusion.estimate`: :class:`TreeEstimate` (what fusion reports of a tree) and
  :class:`TrackStatus`.
- :mod:`edge.fusion.track`: one tree's Kalman state, its systematic floor and its lifecycle.
- :mod:`edge.fusion.treemap`: :class:`TreeMap`, association, lifecycle and duplicate merging.
- :mod:`edge.fusion.observation`: a stem observation's validity, vector and covariances.
- :mod:`edge.fusion.overlap`: whether two confirmed tracks are one stem under a drifting GNSS.
- :mod:`edge.fusion.grid`: the map's grid hash of track ids by position.
- :mod:`edge.fusion.temporal`: the residual-learning paper's temporal DBH filters.
- :mod:`edge.fusion.drift`: the drifting GNSS bias: its correlation time read from the map,
  the share of it a tree's observations average out.
- :mod:`edge.fusion.store`: :class:`TreeStore`, the tree map in SQLite (WAL), kill -9 safe.
"""

from edge.fusion.config import FusionConfig
from edge.fusion.estimate import TrackStatus, TreeEstimate
from edge.fusion.treemap import TreeMap

__all__ = ["FusionConfig", "TrackStatus", "TreeEstimate", "TreeMap"]
