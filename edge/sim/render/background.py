"""Sky, distant forest wall and textured, lit terrain at half resolution."""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge.sim.render.common import (
    _GROUND_TILE,
    _GROUND_TILE_M,
    _WALL_MARGIN_M,
    _WALL_MIN_M,
    _Buffer,
)
from edge.sim.render.lens import _xf
from edge.sim.render.textures import _rgb


class BackgroundMixin:
    """Sky, distant forest wall and textured, lit terrain at half resolution.

    Mixed into ``CameraRenderer``.
    """

    def _background(self, rot: np.ndarray, o: np.ndarray) -> _Buffer:
        """Sky, distant wall and ground at half resolution. Terrain hits, lighting, wall and sky
        colours are cast on a coarse grid (every ``_GEOMETRY_STEP`` px: all smooth) and
        upsampled with normalised weights, so ground, wall and sky never blend; the wall's
        silhouette and the ground texture are then decided per half-resolution pixel."""
        hq, wq = self._rays_quarter.shape[:2]
        hh, wh = self._rays_half.shape[:2]
        dq = _xf(self._rays_quarter.reshape(-1, 3), rot)
        n = dq.shape[0]
        t_g, ok_g = self._ground_hit(dq, o)
        t_w, wall_col, wi, hz, wall_ok = self._wall(dq, o, t_g, ok_g)
        use_w = np.zeros(n, bool)
        use_w[wi[wall_ok]] = True
        use_g = ok_g & ~use_w
        cand = np.zeros(n, np.float32)
        cand[wi] = 1.0
        cand *= ~use_g
        q = (~use_g).astype(np.float32)
        sky = self._sky(dq) * q[:, None]
        wall = np.zeros((n, 3), np.float32)
        wall[wi] = wall_col
        wall *= cand[:, None]
        planes = np.zeros((7, n), np.float32)          # scalar fields, upsampled one by one
        planes[0] = q
        planes[1] = cand
        planes[2] = t_w * q
        planes[3, wi] = hz
        planes[3] *= cand
        gi = np.flatnonzero(use_g)
        if gi.size:
            p = o.astype(np.float32) + t_g[gi, None] * dq[gi]
            planes[4, gi] = t_g[gi]
            planes[5, gi] = 1.0
            planes[6, gi] = self._ground_light(p, dq[gi], t_g[gi])

        def upsample(x: np.ndarray) -> np.ndarray:
            return cv2.resize(x.reshape(hq, wq, -1), (wh, hh), interpolation=cv2.INTER_LINEAR)

        up = [upsample(pl) for pl in planes]
        inv_q = np.float32(1.0) / np.maximum(up[0], np.float32(1e-6))
        colour = upsample(sky)
        colour *= inv_q[..., None]
        cw = up[1]
        depth = np.full((hh, wh), 1e4, np.float32)
        rows = np.flatnonzero((cw > 0.05).any(axis=1))   # the band of rows with wall
        if rows.size:
            b = slice(int(rows[0]), int(rows[-1]) + 1)
            cwb = cw[b]
            treeline = self._treeline_half(cwb, rot, b)
            is_wall = (cwb > 0.05) & (up[3][b] < treeline) & (up[5][b] <= 0.5)  # hz < treeline
            wall_up = cv2.resize(wall.reshape(hq, wq, 3), (wh, hh),
                                 interpolation=cv2.INTER_LINEAR)[b]
            wall_up *= (np.float32(1.0) / np.maximum(cwb, np.float32(1e-6)))[..., None]
            cv2.copyTo(wall_up, is_wall.view(np.uint8), colour[b])
            np.copyto(depth[b], up[2][b] * inv_q[b], where=is_wall)
        self._ground_half(up[4], up[5], up[6], rot, o, colour, depth)
        return _Buffer(colour, depth)

    def _treeline_half(self, cw: np.ndarray, rot: np.ndarray, rows: slice) -> np.ndarray:
        """The wall's treeline height (m) times the wall weight ``cw`` (like the upsampled
        hz x weight it is compared with) per half-resolution pixel of the image ``rows``:
        looked up at each pixel's own azimuth, so the distant crowns keep their pointed tops
        (the coarse grid would round them off)."""
        dh = cv2.transform(self._rays_half[rows], rot[:2].astype(np.float32))
        nw = self._wall_top.size
        ia = ((np.arctan2(dh[..., 1], dh[..., 0]) * np.float32(1.0 / (2 * math.pi))
               + np.float32(0.5)) * np.float32(nw)).astype(np.int32)
        ia %= nw
        out = np.take(self._wall_top, ia)
        out *= cw
        return out

    def _ground_half(self, t_up: np.ndarray, w_up: np.ndarray, l_up: np.ndarray,
                     rot: np.ndarray, o: np.ndarray, colour: np.ndarray,
                     depth: np.ndarray) -> None:
        """Textured ground into the half-resolution colour and depth (in place), from the
        upsampled coarse range and light (normalised by the ground weight ``w_up``), computed
        densely over the band of rows that holds ground."""
        gmask = w_up > 0.5
        rows = np.flatnonzero(gmask.any(axis=1))
        if rows.size == 0:
            return
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        gm = gmask[r0:r1]
        wg = np.maximum(w_up[r0:r1], 1e-3)
        tg = t_up[r0:r1] / wg
        light = l_up[r0:r1] / wg
        dh = cv2.transform(self._rays_half[r0:r1], rot.astype(np.float32))
        c8 = self._ground_albedo_dense(tg, dh, o, gm)
        f = np.exp(np.float32(-self.style.haze) * tg)
        c = c8.astype(np.float32)
        c *= (light * f * np.float32(1.0 / 255.0))[..., None]
        c += self._haze_low * (1.0 - f)[..., None]
        cv2.copyTo(c, gm.view(np.uint8), colour[r0:r1])
        np.copyto(depth[r0:r1], tg, where=gm)

    def _ground_albedo_dense(self, t: np.ndarray, d: np.ndarray, o: np.ndarray,
                             mask: np.ndarray) -> np.ndarray:
        """Forest-floor colour (B, W, 3) at range t (B, W) along rays d (B, W, 3) from o, from
        the mip level that matches each pixel's footprint (only ``mask`` pixels are valid)."""
        scale = np.float32(_GROUND_TILE / _GROUND_TILE_M)
        gx = (np.float32(o[0]) + t * d[..., 0]) * scale          # level-0 texel coordinates
        gy = (np.float32(o[1]) + t * d[..., 1]) * scale
        cos_in = np.clip(-d[..., 2], 0.1, 1.0)
        footprint = t * np.float32(2.0 / self.calib.fx) * scale / np.sqrt(cos_in)
        level = np.rint(np.clip(np.log2(np.maximum(footprint, 1e-3)), 0,
                                len(self._ground) - 1)).astype(np.int8)
        level[~mask] = -1
        col = np.zeros((*t.shape, 3), np.uint8)
        for k, tex in enumerate(self._ground):
            sel = level == k
            rows = np.flatnonzero(sel.any(axis=1))
            if rows.size == 0:
                continue
            a, b = int(rows[0]), int(rows[-1]) + 1
            n = np.float32(tex.shape[0])
            f = np.float32(0.5 ** k)
            mx, my = gx[a:b] * f, gy[a:b] * f
            mx -= np.floor(mx / n) * n                  # wrap into the tile (cv2 needs small maps)
            my -= np.floor(my / n) * n
            sub = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            cv2.copyTo(sub, sel[a:b].view(np.uint8), col[a:b])
        return col

    def _sky(self, d: np.ndarray) -> np.ndarray:
        st = self.style
        el = np.clip(d[:, 2], -1.0, 1.0)
        zen = _rgb(0.33, 0.52, 0.85) * (1.0 - st.cloud_cover) + _rgb(0.78, 0.80, 0.83) * \
            st.cloud_cover
        hor = 0.5 * self._haze_rgb + _rgb(0.42, 0.44, 0.46)
        a = np.clip(el, 0.0, 1.0)[:, None] ** 0.6
        sky = hor * (1.0 - a) + zen * a
        up = d[:, 2] > 0.03
        if np.any(up):
            du = d[up]
            scale = 40.0 / du[:, 2]
            cl = self._clouds[(du[:, 1] * scale).astype(np.int64) % 512,
                              (du[:, 0] * scale).astype(np.int64) % 512]
            cover = np.clip((cl - (1.2 - 2.4 * st.cloud_cover)) * 1.5, 0.0, 1.0)[:, None]
            cloud_col = _rgb(0.93, 0.93, 0.95) * (0.85 + 0.1 * cl[:, None])
            sky[up] = sky[up] * (1.0 - cover) + cloud_col * cover
        cos_sun = _xf(d, self._sun[None, :])[:, 0]
        glow = (np.exp((cos_sun - 1.0) * 30.0) * 0.35 * (1.0 - 0.6 * st.cloud_cover)
                + np.exp((cos_sun - 1.0) * 2000.0) * 1.5)
        return (sky + glow[:, None] * _rgb(1.0, 0.95, 0.85)).astype(np.float32)

    def _wall(self, d: np.ndarray, o: np.ndarray, t_ground: np.ndarray, ground_hit: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The distant forest just outside the scene bounds, for rays (N, 3) whose ground hit
        (if any) lies beyond it: distance (N,) m; for the M candidate rays their indices,
        colour (M, 3), height above the wall's foot hz (M,) m and whether the wall is hit."""
        st = self.style
        e0, e1, n0, n1 = self.scene.bounds
        dh = np.hypot(d[:, 0], d[:, 1]) + 1e-9
        ux, uy = d[:, 0] / dh, d[:, 1] / dh
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(ux > 0, (e1 - o[0]) / ux, (e0 - o[0]) / ux)
            ty = np.where(uy > 0, (n1 - o[1]) / uy, (n0 - o[1]) / uy)
        exit_d = np.nan_to_num(np.minimum(np.abs(tx), np.abs(ty)), nan=_WALL_MIN_M,
                               posinf=_WALL_MIN_M)
        t_w = (np.maximum(exit_d + _WALL_MARGIN_M, _WALL_MIN_M) / dh).astype(np.float32)
        idx = np.flatnonzero(~ground_hit | (t_ground > t_w))
        dd, tw = d[idx], t_w[idx]
        az = np.arctan2(dd[:, 1], dd[:, 0])
        nw = self._wall_trunks.size
        ia = ((az / (2 * math.pi) + 0.5) * nw).astype(np.int64) % nw
        zg = self._height(o[0] + tw * dd[:, 0], o[1] + tw * dd[:, 1])
        hz = o[2] + tw * dd[:, 2] - zg
        nz = self._wall_noise[(np.clip(hz, 0, 30) * 6).astype(np.int64) % 256, ia % 256]
        in_canopy = hz > self._wall_base[ia] + 0.8 * nz
        ok = (hz < self._wall_top[ia]) & ((hz > -1.0) | ~ground_hit[idx])
        trunk = self._wall_trunks[ia][:, None]
        nzc = nz[:, None]
        dark = _rgb(0.17, 0.18, 0.14) * (1.0 + 0.15 * nzc)
        trunk_col = _rgb(0.33, 0.30, 0.26) * (0.9 + 0.1 * nzc)
        leaves = _rgb(0.14, 0.22, 0.11) * (1.0 + 0.25 * nzc)
        col = np.where(in_canopy[:, None], leaves, dark * (1.0 - trunk) + trunk_col * trunk)
        col = col * np.float32(st.ambient + 0.3 * st.sun_strength)
        floor = np.clip(1.0 - hz / 2.5, 0.0, 1.0)[:, None]
        col = col * (1.0 - floor) + floor * self._floor_far * (1.0 + 0.1 * nzc)
        col = self._haze(col.astype(np.float32), t_w[idx], hz)
        return t_w, col.astype(np.float32), idx, hz, ok
