"""Terrain raster, ray-terrain intersection, lighting and haze."""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge.sim.render.common import _WALL_MARGIN_M, _WALL_MIN_M
from edge.sim.render.lens import _sample, _xf
from edge.sim.terrainraster import terrain_raster


class TerrainMixin:
    """Terrain raster, ray-terrain intersection, lighting and haze.

    Mixed into ``CameraRenderer``.
    """

    def _init_lightmap(self) -> None:
        """Bake ground light (stem shadows, ambient occlusion at stem bases) into a raster."""
        e0, e1, n0, n1 = self.scene.bounds
        pad = 10.0
        e0, e1, n0, n1 = e0 - pad, e1 + pad, n0 - pad, n1 + pad
        res = max(0.05, max(e1 - e0, n1 - n0) / 4096.0)
        nw, nh = math.ceil((e1 - e0) / res), math.ceil((n1 - n0) / res)
        shadow = np.ones((nh, nw), np.float32)
        ao = np.ones((nh, nw), np.float32)
        sun = self._sun
        sdir = -sun[:2] / max(float(np.hypot(sun[0], sun[1])), 1e-6)
        per_m = 1.0 / max(math.tan(math.radians(self.style.sun_elevation_deg)), 0.05)
        for stem, look in zip(self.scene.stems, self._looks, strict=True):
            px = ((look.base[0] - e0) / res, (look.base[1] - n0) / res)
            r = float(stem.dbh_cm) / 200.0
            length = min(float(stem.crown_base_m), 12.0) * per_m / res
            p1 = (px[0] + sdir[0] * length, px[1] + sdir[1] * length)
            cv2.line(shadow, (round(px[0]), round(px[1])), (round(p1[0]), round(p1[1])), 0.0,
                     max(1, round(2 * r / res)), cv2.LINE_AA)
            cv2.circle(ao, (round(px[0]), round(px[1])), max(2, round(3 * r / res)), 0.5, -1,
                       cv2.LINE_AA)
        shadow = cv2.GaussianBlur(shadow, (0, 0), max(0.5, 0.04 / res))
        ao = cv2.GaussianBlur(ao, (0, 0), max(1.0, 0.3 / res))
        self._lightmap_img = np.ascontiguousarray(np.stack([shadow, ao], axis=-1))
        self._lm_origin = (e0, n0)
        self._lm_res = res
        self._init_terrain_raster()
        ce, cn = 0.5 * (e0 + e1), 0.5 * (n0 + n1)
        self._z_ref = float(np.asarray(self.scene.terrain.height(np.array([ce]), np.array([cn])))
                            .reshape(-1)[0])

    def _init_terrain_raster(self) -> None:
        """Terrain height and gradient on a grid over the bounds plus 150 m (bilinear lookups
        are ~10x cheaper than the analytic sums; the error is far below a millimetre)."""
        e0, e1, n0, n1 = self.scene.bounds
        pad = 150.0
        e0, e1, n0, n1 = e0 - pad, e1 + pad, n0 - pad, n1 + pad
        res = max(0.25, max(e1 - e0, n1 - n0) / 2048.0)
        ter = self.scene.terrain
        if hasattr(ter, "height_and_gradient"):   # the raster the LiDAR uses too (shared)
            shared = terrain_raster(ter, tuple(float(b) for b in self.scene.bounds), pad)
            raster = shared._hgg
            e0, n0, res = shared.origin[0], shared.origin[1], shared.res
        else:
            ee = e0 + res * np.arange(math.ceil((e1 - e0) / res) + 1)
            nn = n0 + res * np.arange(math.ceil((n1 - n0) / res) + 1)
            eg, ng = np.meshgrid(ee, nn)
            hgt = np.asarray(ter.height(eg, ng), np.float64)
            nrm = np.asarray(ter.normal(eg, ng), np.float64)
            raster = np.stack([hgt, -nrm[..., 0] / nrm[..., 2], -nrm[..., 1] / nrm[..., 2]],
                              axis=-1).astype(np.float32)
        self._ter_raster = np.ascontiguousarray(raster, np.float32)
        self._ter_height = np.ascontiguousarray(self._ter_raster[..., 0])   # for _height
        self._max_slope = float(np.hypot(raster[..., 1], raster[..., 2]).max()) + 0.02
        self._z_max = float(raster[..., 0].max()) + 0.1
        self._ter_origin = (float(e0), float(n0))
        self._ter_res = float(res)

    def _terrain(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray]:
        """Ground height (m) and gradient (dh/de, dh/dn) at site (e, n), from the raster."""
        e0, n0 = self._ter_origin
        out = _sample(self._ter_raster, (np.asarray(e) - e0) / self._ter_res,
                      (np.asarray(n) - n0) / self._ter_res, cv2.BORDER_REPLICATE)
        return out[:, 0], out[:, 1], out[:, 2]

    def _height(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Ground height (m) at site (e, n) from the raster: ``_terrain(e, n)[0]`` exactly
        (cv2 interpolates each channel alike), ~2x cheaper."""
        e0, n0 = self._ter_origin
        return _sample(self._ter_height, (np.asarray(e) - e0) / self._ter_res,
                       (np.asarray(n) - n0) / self._ter_res, cv2.BORDER_REPLICATE)[:, 0]

    def _ground_hit(self, d: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray-terrain intersection: distance (N,) m and a hit flag; tangent plane + Newton."""
        ter = self.scene.terrain
        z0 = float(np.asarray(ter.height(np.array([o[0]]), np.array([o[1]]))).reshape(-1)[0])
        n0 = np.asarray(ter.normal(np.array([o[0]]), np.array([o[1]])), np.float64).reshape(3)
        denom = _xf(d, n0[None, :])[:, 0]
        down = denom < -1e-4
        t0 = np.where(down, n0[2] * (z0 - o[2]) / np.where(down, denom, -1.0), -1.0)
        t_out = np.full(d.shape[0], np.inf, np.float32)
        hit = np.zeros(d.shape[0], bool)
        idx = np.flatnonzero((t0 > 0) & (t0 < 3000.0))
        if idx.size == 0:
            return t_out, hit
        dd = d[idx]
        t = t0[idx].astype(np.float32)
        g = np.zeros_like(t)
        for _ in range(4):
            hz, ge, gn = self._terrain(o[0] + t * dd[:, 0], o[1] + t * dd[:, 1])
            g = o[2] + t * dd[:, 2] - hz
            gp = dd[:, 2] - (ge * dd[:, 0] + gn * dd[:, 1])
            gp = np.where(gp > -1e-3, -1e-3, gp)
            t = np.clip(t - g / gp, 0.01, 3000.0)
        ok = np.abs(g) < 0.02 + 0.0005 * t
        for frac in (0.3, 0.6, 0.85):           # no earlier crossing (Newton found a far root)
            tf = t * frac
            hz = self._height(o[0] + tf * dd[:, 0], o[1] + tf * dd[:, 1])
            ok &= o[2] + tf * dd[:, 2] - hz > 0
        t_out[idx] = t
        hit[idx] = ok
        # rays Newton did not settle (grazing): march geometric steps, then bisect the bracket
        settled = np.zeros(d.shape[0], bool)
        settled[idx[ok]] = True
        horiz = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-6)
        rise = d[:, 2] / horiz
        _, ge0, gn0 = self._terrain(np.array([o[0]]), np.array([o[1]]))
        uphill = (ge0[0] * d[:, 0] + gn0[0] * d[:, 1]) / horiz      # ground slope along the ray
        reach = np.minimum(uphill + 0.08, self._max_slope)          # + undulation allowance
        retry = np.flatnonzero(~settled & (rise < reach))
        if retry.size:
            self._march_ground(d, o, retry, t_out, hit)
        return t_out, hit

    def _march_ground(self, d: np.ndarray, o: np.ndarray, idx: np.ndarray, t_out: np.ndarray,
                      hit: np.ndarray) -> None:
        """First crossing of the terrain along rays ``idx`` (in place into t_out and hit)."""
        dd = d[idx]
        steps = np.geomspace(0.3, 400.0, 20).astype(np.float32)
        prev_t = np.zeros(idx.size, np.float32)
        hz0 = self._height(np.array([o[0]]), np.array([o[1]]))[0]
        prev_g = np.full(idx.size, o[2] - hz0, np.float32)
        lo = np.full(idx.size, np.nan, np.float32)
        hi = np.full(idx.size, np.nan, np.float32)
        open_ = np.ones(idx.size, bool)
        e0, e1, n0, n1 = self.scene.bounds
        reach = max(math.hypot(e - o[0], n - o[1]) for e in (e0, e1) for n in (n0, n1))
        t_cap = (reach + _WALL_MARGIN_M + _WALL_MIN_M) / np.maximum(
            np.hypot(dd[:, 0], dd[:, 1]), 1e-3)               # beyond: the wall covers it
        z_top = self._z_max
        for ts in steps:
            open_ &= (ts < t_cap) & ~((dd[:, 2] >= 0) & (o[2] + ts * dd[:, 2] > z_top))
            k = np.flatnonzero(open_)
            if k.size == 0:
                break
            hz = self._height(o[0] + ts * dd[k, 0], o[1] + ts * dd[k, 1])
            g = o[2] + ts * dd[k, 2] - hz
            cross = (g <= 0) & (prev_g[k] > 0)
            kc = k[cross]
            lo[kc], hi[kc] = prev_t[k][cross], ts
            open_[kc] = False
            prev_t[k], prev_g[k] = ts, g
        open_ = np.isnan(lo)
        k = np.flatnonzero(~open_)
        if k.size == 0:
            return
        a, b = lo[k], hi[k]
        for _ in range(9):
            m = 0.5 * (a + b)
            g = o[2] + m * dd[k, 2] - self._height(o[0] + m * dd[k, 0], o[1] + m * dd[k, 1])
            a = np.where(g > 0, m, a)
            b = np.where(g > 0, b, m)
        t_out[idx[k]] = 0.5 * (a + b)
        hit[idx[k]] = True

    def _ground_light(self, p: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Light factor (N,) on the ground at p: sun through the canopy, stem shadows, ambient
        occlusion, a large-scale tint, and darkening of the far floor (occluded by vegetation)."""
        _, ge, gn = self._terrain(p[:, 0], p[:, 1])
        nn = np.stack([-ge, -gn, np.ones_like(ge)], axis=1)
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        mu = (p[:, 0] * 0.5).astype(np.int64) % 256
        mv = (p[:, 1] * 0.5).astype(np.int64) % 256
        tint = 1.0 + 0.15 * self._macro[mv, mu]
        far = 0.65 + 0.35 * np.exp(-t / 25.0)
        return self._light(p, nn, d, ground=True) * tint * far

    def _dapple_at(self, p: np.ndarray) -> np.ndarray:
        """Fraction of the sun reaching points p (N, 3) through the canopy (0..1)."""
        return self._dapple_xyz(p[:, 0], p[:, 1], p[:, 2])

    def _dapple_xyz(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``_dapple_at`` of points given by their coordinate arrays (N,) each."""
        sun = self._sun
        lift = np.clip(18.0 - (z - self._z_ref), 0.0, None) / max(float(sun[2]), 0.1)
        du = ((x + sun[0] * lift) * 10.0).astype(np.int64)
        dv = ((y + sun[1] * lift) * 10.0).astype(np.int64)
        du &= 511                                     # == % 512 (floor modulo), cheaper
        dv &= 511
        dv <<= 9
        dv += du
        return np.take(self._dapple_lit.reshape(-1), dv)      # [dv, du] of the 512 x 512 map

    def _light(self, p: np.ndarray, nn: np.ndarray, d: np.ndarray, *, ground: bool) -> np.ndarray:
        """Light factor (N,) at surface points p with unit normals nn, seen along rays d."""
        st = self.style
        lam = np.clip(_xf(nn, self._sun[None, :])[:, 0], 0.0, None)
        lit = self._dapple_at(p)
        if ground:
            e0, n0 = self._lm_origin
            lm = _sample(self._lightmap_img, (p[:, 0] - e0) / self._lm_res,
                         (p[:, 1] - n0) / self._lm_res, cv2.BORDER_REPLICATE)
            lit = lit * lm[:, 0]
            amb = st.ambient * lm[:, 1]
        else:
            facing = np.clip(-np.einsum("ij,ij->i", nn, d), 0.0, 1.0)
            amb = st.ambient * (0.5 + 0.5 * facing)
        return (amb + st.sun_strength * lam * lit).astype(np.float32)

    def _haze_colour(self, z_rel: np.ndarray | float) -> np.ndarray:
        """Colour of the air light at height z_rel (m) above the ground: darker and greener
        near the floor (light scattered in the shaded understorey), brighter above 8 m."""
        w = np.clip(np.asarray(z_rel, np.float32) / 8.0, 0.0, 1.0)[..., None]
        return self._haze_low * (1.0 - w) + self._haze_rgb * w

    def _haze(self, col: np.ndarray, t: np.ndarray, z_rel: np.ndarray | float) -> np.ndarray:
        """Distance haze on colours (N, 3) at ranges t (N,) m and heights z_rel above ground."""
        f = np.exp(np.float32(-self.style.haze) * t)[:, None]
        air = self._haze_colour(z_rel)
        out = col - air
        out *= f
        out += air
        return out
