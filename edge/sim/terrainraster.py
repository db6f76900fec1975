"""The terrain's height and gradient tabulated on a grid: bilinear lookups that are several times
cheaper than the analytic sum of sinusoids (``forest.Terrain``), for the LiDAR's ray-terrain
intersections.

Site ENU metres. The grid covers the scene bounds plus ``pad_m`` at ``res_m`` spacing (0.25 m:
the interpolation error of the smooth undulation is a fraction of a millimetre; OpenCV's
bilinear weights are quantised to 1/32 of a cell, which adds at most slope x 4 mm, about 1 mm,
far below the LiDAR's 3 cm range noise). Outside the grid the edge values repeat.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import cv2
import numpy as np

_COLS = 1024  # lookups are laid out as (rows, _COLS) maps for cv2.remap


class TerrainRaster:
    """Height (m) and gradient (dh/de, dh/dn) of ``terrain`` on a grid over ``bounds`` (e0, e1,
    n0, n1) plus ``pad_m``; ``height_and_gradient`` / ``height`` take site (e, n) arrays (N,)
    and return float32 arrays (N,)."""

    def __init__(self, terrain: Any, bounds: tuple[float, float, float, float],
                 pad_m: float = 150.0, res_m: float = 0.25) -> None:
        e0, e1, n0, n1 = (float(b) for b in bounds)
        e0, e1, n0, n1 = e0 - pad_m, e1 + pad_m, n0 - pad_m, n1 + pad_m
        res = max(float(res_m), max(e1 - e0, n1 - n0) / 8192.0)   # cv2.remap: < 32767 cells
        ee = e0 + res * np.arange(math.ceil((e1 - e0) / res) + 1)
        nn = n0 + res * np.arange(math.ceil((n1 - n0) / res) + 1)
        eg, ng = np.meshgrid(ee, nn)
        h, ge, gn = terrain.height_and_gradient(eg, ng)
        self._hgg = np.ascontiguousarray(np.stack([h, ge, gn], axis=-1).astype(np.float32))
        self._h = np.ascontiguousarray(self._hgg[..., 0])
        self.origin = (e0, n0)
        self.res = res

    def _maps(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        size = e.size
        rows = -(-size // _COLS)
        mx = np.empty(rows * _COLS, np.float32)
        my = np.empty(rows * _COLS, np.float32)
        inv = np.float32(1.0 / self.res)
        np.multiply(np.subtract(e, np.float32(self.origin[0]), dtype=np.float32), inv,
                    out=mx[:size])
        np.multiply(np.subtract(n, np.float32(self.origin[1]), dtype=np.float32), inv,
                    out=my[:size])
        mx[size:] = 0.0
        my[size:] = 0.0
        return mx.reshape(rows, _COLS), my.reshape(rows, _COLS), size

    def height_and_gradient(self, e: np.ndarray, n: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(height m, dh/de, dh/dn) at site (e, n) metres, float32 (N,) each."""
        e, n = np.ravel(e), np.ravel(n)
        if e.size == 0:
            z = np.zeros(0, np.float32)
            return z, z, z
        mx, my, size = self._maps(e, n)
        out = cv2.remap(self._hgg, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = out.reshape(-1, 3)[:size]
        return out[:, 0], out[:, 1], out[:, 2]

    def height(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Height (m) at site (e, n) metres (any shape; the result has it), float32."""
        shape = np.broadcast(e, n).shape
        e, n = np.broadcast_to(e, shape).ravel(), np.broadcast_to(n, shape).ravel()
        if e.size == 0:
            return np.zeros(shape, np.float32)
        mx, my, size = self._maps(e, n)
        out = cv2.remap(self._h, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1)[:size].reshape(shape)


@functools.lru_cache(maxsize=4)
def terrain_raster(terrain: Any, bounds: tuple[float, float, float, float],
                   pad_m: float = 150.0) -> TerrainRaster:
    """The (shared, read-only) raster of one scene's terrain."""
    return TerrainRaster(terrain, tuple(float(b) for b in bounds), pad_m)
