"""Fallen logs: bark-textured cylinders ray-cast at full resolution."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from edge.sim.render.common import _BARK_TILE, _BARK_TILE_M, _NEAR_M, _Buffer
from edge.sim.render.lens import _xf
from edge.sim.render.textures import _rgb


class LogsMixin:
    """Fallen logs as bark-textured cylinders.

    Mixed into ``CameraRenderer``.
    """

    def _draw_logs(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray, R: np.ndarray) -> None:
        logs = list(getattr(self.scene, "logs", ()))
        if not logs:
            return
        k = 8
        frac = np.linspace(0.0, 1.0, k)[None, :, None]
        p0 = np.stack([np.asarray(lg.p0_enu, np.float64) for lg in logs])
        p1 = np.stack([np.asarray(lg.p1_enu, np.float64) for lg in logs])
        rad = np.array([float(lg.radius_m) for lg in logs])
        centres = p0[:, None, :] + frac * (p1 - p0)[:, None, :]
        seg = np.linalg.norm(p1 - p0, axis=1) / (k - 1)
        radii = np.sqrt(rad ** 2 + (0.5 * seg) ** 2)[:, None] * np.ones((1, k))
        near = np.linalg.norm(centres[:, k // 2] - o, axis=1) < self._max_range
        boxes = self._boxes(centres, radii, R, o)
        for i, lg in enumerate(logs):
            x0, y0, x1, y1 = (int(v) for v in boxes[i])
            if near[i] and x1 > x0 and y1 > y0:
                self._cast_log(fb, rot, o, lg, i, (x0, y0, x1, y1))

    def _cast_log(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray, log: Any, index: int,
                  box: tuple[int, int, int, int]) -> None:
        x0, y0, x1, y1 = box
        p0 = np.asarray(log.p0_enu, np.float64)
        p1 = np.asarray(log.p1_enu, np.float64)
        length = float(np.linalg.norm(p1 - p0))
        if length <= 0:
            return
        u64 = (p1 - p0) / length
        r = float(log.radius_m)
        d = _xf(self._rays_cam[y0:y1, x0:x1].reshape(-1, 3), rot)
        u = u64.astype(np.float32)
        w = o - p0
        wu = float(w @ u64)
        wp = (w - wu * u64).astype(np.float32)
        du = _xf(d, u[None, :])[:, 0]
        dp = d - du[:, None] * u
        a = np.einsum("ij,ij->i", dp, dp)
        b = _xf(dp, wp[None, :])[:, 0]
        disc = b * b - a * (float(wp @ wp) - r * r)
        cand = np.flatnonzero((disc > 0) & (a > 1e-9))
        if cand.size == 0:
            return
        t = (-b[cand] - np.sqrt(disc[cand])) / a[cand]
        s_ax = wu + t * du[cand]
        ok = (t > _NEAR_M) & (s_ax >= 0) & (s_ax <= length)
        pix, t, s_ax = cand[ok], t[ok], s_ax[ok]
        win = t < fb.depth[y0:y1, x0:x1].reshape(-1)[pix]
        if not np.any(win):
            return
        pix, t, s_ax = pix[win], t[win], s_ax[win]
        dsel = d[pix]
        q = wp[None, :] + t[:, None] * dp[pix]
        nrm = q / (np.linalg.norm(q, axis=1, keepdims=True) + 1e-9)
        side = np.cross(u64, np.array([0.0, 0.0, 1.0]))
        side /= np.linalg.norm(side) + 1e-9
        up = np.cross(side, u64)
        ts = _xf(nrm, np.stack([up, side]))
        theta = np.arctan2(ts[:, 0], ts[:, 1])
        th, tw = _BARK_TILE
        tex = self._bark_mip(1 + index % 2, 1)
        cu = ((theta / (2 * math.pi) + 0.5) * 2 * tw).astype(np.int64) % tw
        cv = (s_ax / _BARK_TILE_M[0] * th).astype(np.int64) % th
        col = tex[cv * tw + cu] * _rgb(0.6, 0.6, 0.5)
        p = o + t[:, None].astype(np.float64) * dsel
        col = col * self._light(p, nrm, dsel, ground=False)[:, None]
        fb.write(x0, y0, x1, pix, t, self._haze(col.astype(np.float32), t, 0.0), 0)
