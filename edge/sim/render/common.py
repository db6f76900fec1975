"""Shared constants and per-object records of the camera renderer."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

_NEAR_M = 0.05            # near clipping distance of the ray casts (m)
_MAX_RANGE_M = 250.0      # objects beyond this range (or beyond the haze) are not drawn (m)
_WALL_MIN_M = 45.0        # the distant-forest wall is at least this far (horizontal, m)
_WALL_MARGIN_M = 12.0     # and this far beyond the scene bounds (m)
_BARK_TILE = (512, 128)   # bark texture tile (rows along the height, columns around the stem)
_BARK_TILE_M = (2.0, 0.5)  # the tile's size on the stem (height, arc length) at scale 1 (m)
_GROUND_TILE = 2048       # ground texture tile side (px)
_GROUND_TILE_M = 12.0     # its side on the ground (m)
_SPECIES = ("beech", "pine", "spruce", "birch")
_GEOMETRY_STEP = 16       # sky, wall and terrain hits are cast every 16th pixel (smooth)
_STEM_ITERATIONS = 2      # fixed-point steps on the outline radius after the bounding cylinder
_STEM_SPHERES = 96        # bounding spheres along each stem (tight per-height screen masks)
_ROUND, _CONE, _FLAT = 0, 1, 2     # foliage sprite shapes
_SPRITE = 256                      # sprite template side (px)
_N_VARIANTS = 3                    # templates per shape


@dataclass(frozen=True)
class _StemLook:
    species: int                 # index into _SPECIES
    tint: np.ndarray             # (3,) colour factor for this tree
    n_wrap: int                  # bark tiles around the circumference
    axis_dir: np.ndarray         # (3,) unit axis direction (site ENU)
    base: np.ndarray             # (3,) axis point at the base (site ENU)
    cos_lean: float
    r_bound: float               # upper bound of the outline radius over the whole stem (m)
    top_h: float                 # height above base where the drawn stem ends (m)
    moss_side: float             # azimuth of the mossy side (rad, ENU)


def _rows_view(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float32 (..., 3) array viewed as a flat array of 12-byte rows (numpy
    gathers and scatters whole rows this way ~3x faster than with 2-D fancy indexing)."""
    return a.reshape(-1, 3).view(np.dtype((np.void, 12))).reshape(-1)


def _take_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows ``a.reshape(-1, 3)[idx]`` of a C-contiguous float32 array, as (N, 3)."""
    return np.take(_rows_view(a), idx).view(np.float32).reshape(-1, 3)


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (N,) of (N, 3) arrays (``b`` may be (1, 3)); ~2x cheaper than
    ``np.einsum("ij,ij->i")`` for 3-wide rows."""
    p = a * b
    out = p[:, 0] + p[:, 1]
    out += p[:, 2]
    return out


@dataclass
class _Buffer:
    """Colour (H, W, 3) float, depth (H, W) m and optional stem instance ids (H, W)."""

    colour: np.ndarray
    depth: np.ndarray
    instance: np.ndarray | None = None

    def write(self, x0: int, y0: int, x1: int, pix: np.ndarray, t: np.ndarray,
              col: np.ndarray, tree_id: int) -> None:
        """Write winning pixels ``pix`` (flat indices inside the box) of one surface."""
        w = x1 - x0
        rows = y0 + pix // w
        cols = x0 + pix % w
        self.depth[rows, cols] = t
        self.colour[rows, cols] = col
        if self.instance is not None:
            self.instance[rows, cols] = tree_id

    def write_flat(self, flat: np.ndarray, t: np.ndarray, col: np.ndarray, tree_id: int) -> None:
        """Write winning pixels at flat full-image indices ``flat`` of one surface."""
        self.depth.reshape(-1)[flat] = t
        _rows_view(self.colour)[flat] = _rows_view(np.ascontiguousarray(col, np.float32))
        if self.instance is not None:
            self.instance.reshape(-1)[flat] = tree_id


class _RadiusTable:
    """``Stem.radius`` tabulated on a polar-angle x height grid (512 angles; heights every
    2 cm up to 2 m, every 25 cm above), looked up nearest in angle and linear in height (all
    stems' tables at once: ``StemsMixin._radius_lookup``)."""

    _N_THETA = 512
    _FINE_H, _FINE_TOP, _COARSE_H = 0.02, 2.0, 0.25

    def __init__(self, stem: Any, top_h: float) -> None:
        fine = np.arange(0.0, self._FINE_TOP, self._FINE_H)
        coarse = np.arange(self._FINE_TOP, max(top_h, self._FINE_TOP) + self._COARSE_H,
                           self._COARSE_H)
        self._n_fine = fine.size
        h = np.concatenate([fine, coarse])
        theta = (np.arange(self._N_THETA) + 0.5) / self._N_THETA * 2 * math.pi - math.pi
        tab = np.asarray(stem.radius(theta[None, :], h[:, None]), np.float32)
        tab[h > top_h] = 0.0
        self._flat = np.ascontiguousarray(tab).reshape(-1)
        self._rows = h.size

