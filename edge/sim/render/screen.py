"""Screen-space bounds of objects: projection, sphere-chain boxes, tile masks."""

from __future__ import annotations

import numpy as np

from edge.sim.render.common import _NEAR_M
from edge.sim.render.lens import _distort


class ScreenMixin:
    """Screen-space bounds of objects: projection, sphere-chain boxes, tile masks.

    Mixed into ``CameraRenderer``.
    """

    def _project(self, pc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distorted pixel coordinates of camera-frame points (..., 3); ``ok`` where the point
        is in front and inside the region where the lens model is valid."""
        z = pc[..., 2]
        zs = np.where(z > _NEAR_M, z, 1.0)
        x, y = pc[..., 0] / zs, pc[..., 1] / zs
        ok = (z > _NEAR_M) & (x * x + y * y < self._r_valid ** 2)
        xd, yd = _distort(x, y, self._dist)
        return self.calib.fx * xd + self.calib.cx, self.calib.fy * yd + self.calib.cy, ok

    def _boxes(self, centres: np.ndarray, radii: np.ndarray, R: np.ndarray,
               o: np.ndarray) -> np.ndarray:
        """Conservative full-resolution screen boxes of chains of spheres.

        ``centres`` (M, K, 3) site ENU, ``radii`` (M, K) m: object m is the union of its K
        spheres. Returns (M, 4) int boxes x0, y0, x1, y1 (exclusive), empty where x1 <= x0.
        """
        boxes, unsure = self._proj_boxes(centres, radii, R, o)
        for m in np.flatnonzero(unsure.any(axis=1)):
            boxes[m] = self._tile_box(centres[m], radii[m], R, o)
        return self._clip_boxes(boxes)

    def _clip_boxes(self, boxes: np.ndarray) -> np.ndarray:
        boxes[..., [0, 2]] = np.clip(boxes[..., [0, 2]], 0, self._w)
        boxes[..., [1, 3]] = np.clip(boxes[..., [1, 3]], 0, self._h)
        return boxes.astype(np.int64)

    def _proj_boxes(self, centres: np.ndarray, radii: np.ndarray, R: np.ndarray,
                    o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unclipped float boxes (M, 4) of the projectable spheres of each chain, and (M, K)
        flags of the spheres whose box cannot be projected (they need the tile test)."""
        pc = (centres - o) @ R                                   # (M, K, 3) camera frame
        # the corners of each sphere's bounding cube: a pinhole projects the cube (which holds
        # the sphere) into the hull of its projected corners; the margins below absorb the
        # lens distortion
        offs = np.array([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)
                         for sz in (-1.0, 1.0)])
        pts = pc[..., None, :] + radii[..., None, None] * offs
        u, v, ok = self._project(pts)
        dist = np.linalg.norm(pc, axis=-1)
        ang_r = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0.0, 1.0))
        out_of_view = (dist > radii) & (
            np.arccos(np.clip(pc[..., 2] / np.maximum(dist, 1e-9), -1.0, 1.0))
            - ang_r > self._fov_max)
        behind = ((pc[..., 2] + radii < _NEAR_M) | out_of_view)[..., None]
        unsure = (~ok & ~behind).any(axis=2)
        big = 1e9
        x0 = np.floor(np.where(ok, u, big).min(axis=(1, 2))) - 2
        y0 = np.floor(np.where(ok, v, big).min(axis=(1, 2))) - 2
        x1 = np.ceil(np.where(ok, u, -big).max(axis=(1, 2))) + 3
        y1 = np.ceil(np.where(ok, v, -big).max(axis=(1, 2))) + 3
        return np.stack([x0, y0, x1, y1], axis=1), unsure

    def _tile_hits(self, centres: np.ndarray, radii: np.ndarray, R: np.ndarray,
                   o: np.ndarray) -> np.ndarray | None:
        """Which 16 px tiles (grid shape, bool) a sphere chain may cover, from the real
        per-pixel rays (where a sphere crosses the image plane or leaves the region where the
        lens model is valid); None when the camera is inside a sphere (all tiles)."""
        _, axis, half, grid = self._tiles
        v = (centres - o) @ R                                     # camera frame (K, 3)
        dist = np.linalg.norm(v, axis=1)
        if np.any(dist <= radii):
            return None
        ang = np.arccos(np.clip(axis @ (v / dist[:, None]).T, -1.0, 1.0))   # (T, K)
        lim = half[:, None] + np.arcsin(np.clip(radii / dist, 0.0, 1.0))[None, :]
        return np.any(ang < lim, axis=1).reshape(grid)

    def _tile_box(self, centres: np.ndarray, radii: np.ndarray, R: np.ndarray,
                  o: np.ndarray) -> np.ndarray:
        """Screen box of a sphere chain from ``_tile_hits``."""
        hit = self._tile_hits(centres, radii, R, o)
        if hit is None:
            return np.array([0, 0, self._w, self._h], np.float64)
        if not hit.any():
            return np.array([0, 0, 0, 0], np.float64)
        t, grid = self._tiles[0], self._tiles[3]
        rows = np.flatnonzero(hit.any(axis=1))
        cols = np.flatnonzero(hit.any(axis=0))
        x1 = self._w if cols[-1] == grid[1] - 1 else (cols[-1] + 1) * t
        y1 = self._h if rows[-1] == grid[0] - 1 else (rows[-1] + 1) * t
        return np.array([cols[0] * t, rows[0] * t, x1, y1], np.float64)

    def _tile_mask(self, hit: np.ndarray | None) -> np.ndarray:
        """Full-image bool mask of hit tiles (the last row and column reach the image edge)."""
        if hit is None:
            return np.ones((self._h, self._w), bool)
        t = self._tiles[0]
        gh, gw = hit.shape
        up = np.repeat(np.repeat(hit, t, axis=0), t, axis=1)
        full = np.zeros((self._h, self._w), bool)
        full[:gh * t, :gw * t] = up
        full[gh * t:, :gw * t] = up[-1:, :]
        full[:, gw * t:] = full[:, gw * t - 1:gw * t]
        return full
