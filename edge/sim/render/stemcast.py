"""Stems: the analytic ray cast of their outlines (near to far) and their bark shading (all
winning pixels of a frame in one vectorised pass)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from edge.sim.render.common import (
    _BARK_TILE,
    _BARK_TILE_M,
    _NEAR_M,
    _SPECIES,
    _STEM_ITERATIONS,
    _Buffer,
    _RadiusTable,
    _rowdot,
    _rows_view,
    _take_rows,
)
from edge.sim.render.lens import _xf
from edge.sim.render.textures import _blur_wrap, _rgb


class StemCastMixin:
    """Ray cast and shading of the stems (``_cast_stems``).

    Mixed into ``CameraRenderer`` (through ``StemsMixin``).
    """

    def _cast_stems(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray,
                    parts: list[tuple[int, np.ndarray, np.ndarray, Any]]) -> np.ndarray:
        """Ray-cast all stems at once: ``parts`` holds (stem index, flat pixel indices, radius
        bound per pixel, box) per stem, near to far; writes the nearest stem surface where it
        beats the buffer's depth and returns the indices into ``parts`` of the stems that won
        pixels.

        Each ray meets the stem's bounding cylinder first (radius ``r_pix``); then, twice, the
        cylinder of the outline radius at the current hit's polar angle and height is
        intersected again (a fixed-point iteration on ``Stem.radius``). Stems are cast one by
        one, near to far, so the depths a nearer stem wrote cull the pixels it hides; the
        winning pixels are shaded in one pass (``_shade_stems``).
        """
        depth = fb.depth.reshape(-1)
        ids = np.array([p[0] for p in parts], np.int64)
        u = self._st_axis[ids]
        w = o[None, :] - self._stem_bases[ids]
        wu = np.einsum("ij,ij->i", w, u)
        wp = w - wu[:, None] * u                          # camera offset across each axis
        c0 = np.einsum("ij,ij->i", wp, wp)
        t_lo = np.maximum(np.sqrt(c0) - self._st_rb[ids], 0.0)   # no hit is nearer than this
        u32, wp32 = np.ascontiguousarray(u, np.float32), np.ascontiguousarray(wp, np.float32)
        ex = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        rec: list[tuple[np.ndarray, ...]] = []
        for k, (i, flat, r_pix, _) in enumerate(parts):        # near to far: nearer stems
            near = depth[flat] > t_lo[k]                      # cull what they hide
            if not near.any():
                continue
            f = flat[near]
            ry = _take_rows(self._rays_cam, f)                # unit rays, camera frame
            # site-frame d.u, d.wp, d.east, d.north (d = rot @ ray); with unit rays
            # |d_perp|^2 = 1 - (d.u)^2 and d_perp.wp = d.wp (wp is across u)
            proj = _xf(ry, np.concatenate([u[k:k + 1], wp[k:k + 1], ex]) @ rot)
            du, b = proj[:, 0], proj[:, 1]
            a = 1.0 - du * du
            r_c = r_pix[near]
            disc = b * b - a * (np.float32(c0[k]) - r_c * r_c)
            cand = np.flatnonzero((disc > 0) & (a > 1e-6))
            if cand.size == 0:
                continue
            a, b, du, disc = a[cand], b[cand], du[cand], disc[cand]
            px = proj[cand, 2] - du * u32[k, 0]        # perpendicular ray components in x, y
            py = proj[cand, 3] - du * u32[k, 1]
            wpx, wpy, wuk = wp32[k, 0], wp32[k, 1], np.float32(wu[k])
            cl, c0k = self._st_cos[i], np.float32(c0[k])
            off, rows = self._rt_off[i], self._rt_rows[i]
            for _ in range(_STEM_ITERATIONS):
                t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
                hgt = (wuk + t * du) * cl
                rad = self._radius_lookup(np.arctan2(wpy + t * py, wpx + t * px), hgt, off, rows)
                disc = b * b - a * (c0k - rad * rad)
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            hgt = (wuk + t * du) * cl
            hit = np.flatnonzero((disc >= 0) & (t > _NEAR_M) & (hgt > -1.0)
                                 & (hgt <= self._st_top[i]))
            fl = f[cand[hit]]
            win = t[hit] < depth[fl]
            if not win.any():
                continue
            sel = hit[win]
            depth[fl[win]] = t[sel]
            rec.append((fl[win], t[sel], hgt[sel], du[sel], _take_rows(ry, cand[sel]),
                        np.full(sel.size, k, np.int32)))
        if not rec:
            return np.zeros(0, np.int64)
        out, t_hit, hgt, du, ry, ph = (np.concatenate(x) for x in zip(*rec, strict=True))
        final = depth[out] == t_hit                          # not hidden by a nearer stem
        if not final.all():
            keep = np.flatnonzero(final)
            ry = _take_rows(ry, keep)
            out, t_hit, hgt, du, ph = (x[keep] for x in (out, t_hit, hgt, du, ph))
        pk = {"u": u32, "wp": wp32, "c0": c0.astype(np.float32)}
        self._shade_stems(fb, o, out, t_hit, hgt, du, _xf(ry, rot), ph, ids, pk)
        return np.unique(ph)

    def _shade_stems(self, fb: _Buffer, o: np.ndarray, out: np.ndarray, t_hit: np.ndarray,
                     hgt: np.ndarray, du: np.ndarray, dd: np.ndarray, ph: np.ndarray,
                     ids: np.ndarray, pk: dict[str, np.ndarray]) -> None:
        """Bark colour, light and haze of the stem pixels ``out`` (flat indices) into the
        buffer's colour and instance ids (their depth is already written)."""
        q = _take_rows(pk["u"], ph)                      # hit point's offset from the axis
        q *= -du[:, None]
        q += dd
        q *= t_hit[:, None]
        q += _take_rows(pk["wp"], ph)
        theta = np.arctan2(q[:, 1], q[:, 0])
        inv = np.sqrt(_rowdot(q, q))
        inv += np.float32(1e-9)
        np.divide(np.float32(1.0), inv, out=inv)
        nrm = q
        nrm *= inv[:, None]
        col = self._bark_colours(ids, ph, theta, hgt, pk)
        # light, then haze: col * light * f + air * (1 - f), f = exp(-haze t)
        st = self.style
        lam = _rowdot(nrm, self._sun[None, :])
        np.maximum(lam, 0.0, out=lam)
        lam *= self._dapple_xyz(o[0] + t_hit * dd[:, 0], o[1] + t_hit * dd[:, 1],
                                o[2] + t_hit * dd[:, 2])
        lam *= np.float32(st.sun_strength)
        facing = _rowdot(nrm, dd)                       # -cos of the view angle
        np.clip(facing, -1.0, 0.0, out=facing)
        light = lam
        light += np.float32(0.5 * st.ambient)
        light -= np.float32(0.5 * st.ambient) * facing
        f = np.exp(np.float32(-st.haze) * t_hit)
        light *= f
        col *= light[:, None]
        w = np.clip(hgt * np.float32(1.0 / 8.0), 0.0, 1.0)
        np.subtract(np.float32(1.0), f, out=f)
        air = (self._haze_rgb - self._haze_low)[None, :] * w[:, None]
        air += self._haze_low
        air *= f[:, None]
        col += air
        _rows_view(fb.colour)[out] = _rows_view(np.ascontiguousarray(col, np.float32))
        fb.instance.reshape(-1)[out] = self._st_id[ids[ph]]

    def _radius_lookup(self, theta: np.ndarray, h: np.ndarray, off: np.ndarray,
                       rows: np.ndarray) -> np.ndarray:
        """``_RadiusTable.lookup`` of many stems at once (tables concatenated in _rt_flat)."""
        rt = _RadiusTable
        n = rt._N_THETA
        h = np.maximum(h, 0.0)
        # row coordinate: h / fine step below _FINE_TOP, then coarse steps (a concave
        # piecewise-linear map, so the smaller of the two lines)
        f = np.minimum(h * np.float32(1.0 / rt._FINE_H),
                       h * np.float32(1.0 / rt._COARSE_H)
                       + np.float32(self._rt_nfine - rt._FINE_TOP / rt._COARSE_H))
        f = np.minimum(f, rows - np.float32(1.001)).astype(np.float32, copy=False)  # f >= 0
        i0 = f.astype(np.int32)
        w = f - i0
        it = ((theta + np.float32(math.pi)) * np.float32(n / (2 * math.pi))).astype(np.int32)
        np.minimum(it, n - 1, out=it)
        np.maximum(it, 0, out=it)
        k = i0 * n
        k += it
        k += off
        r0 = np.take(self._rt_flat, k)
        r0 += (np.take(self._rt_flat, k + n) - r0) * w
        return r0

    def _bark_colours(self, ids: np.ndarray, part: np.ndarray, theta: np.ndarray,
                      hgt: np.ndarray, pk: dict[str, np.ndarray]) -> np.ndarray:
        """Bark colour (N, 3) at polar angles theta and heights hgt of the pixels of parts
        ``part`` (stems ``ids[part]``; ``pk``: the per-part constants of ``_cast_stems``): the
        species' tile at the mip level of each stem's footprint at its distance, tinted, with
        flaky pine tops, moss on one side and a darkened base."""
        th, tw = _BARK_TILE
        sc = self.style.bark_texture_scale
        species = self._st_species[ids]
        texel_m = _BARK_TILE_M[0] * sc / th
        footprint = np.sqrt(pk["c0"].astype(np.float64)) / self.calib.fx / texel_m
        level = np.clip(np.rint(np.log2(np.maximum(footprint, 1e-3)) * 0.8), 0, 2).astype(np.int32)
        base = ((species * 3 + level) * (th * tw)).astype(np.int32)
        wrap = (self._st_wrap[ids] * np.float32(tw / (2 * math.pi))).astype(np.float32)
        cu = theta + np.float32(math.pi)
        cu *= wrap[part]
        ci = cu.astype(np.int32)
        ci &= tw - 1                                  # == % tw (a power of two), cheaper
        cv = (np.maximum(hgt, 0.0) * np.float32(th / (_BARK_TILE_M[0] * sc))).astype(np.int32)
        cv &= th - 1
        cv *= tw
        ci += cv
        ci += base[part]
        col = _take_rows(self._bark_all, ci)
        col *= _take_rows(np.ascontiguousarray(self._st_tint[ids]), part)
        n_part = ids.size
        height = self._st_height[ids]
        pine = np.flatnonzero(species == _SPECIES.index("pine"))
        if pine.size:                      # thin, orange-red flaky bark up the stem
            is_pine = np.zeros(n_part, bool)
            is_pine[pine] = True
            k = np.flatnonzero(is_pine[part] & (hgt > 0.45 * height[part]))
        else:
            k = pine
        if k.size:
            pkk = part[k]
            a = np.clip((hgt[k] - 0.45 * height[pkk]) / 3.0, 0.0, 1.0)[:, None]
            c = col[k]
            mean_c = (np.bincount(pkk, c.sum(axis=1), n_part)
                      / np.maximum(3 * np.bincount(pkk, None, n_part), 1)).astype(np.float32)
            col[k] = c * (1.0 - a) + a * _rgb(0.70, 0.42, 0.26) * (
                0.75 + 0.5 * c / mean_c[pkk, None])
        low = np.flatnonzero(hgt < 1.4)  # moss on one side, soil-darkened base
        if low.size:
            hl = hgt[low]
            pl = part[low]
            moss = np.clip(np.cos(theta[low] - self._st_moss[ids][pl]) - 0.2, 0.0, None)
            moss = (moss * np.clip(1.0 - hl / 1.4, 0.0, 1.0) * 0.7)[:, None]
            dark = 1.0 - np.clip(1.0 - hl / 0.25, 0.0, 1.0) * 0.4
            birch = (species == _SPECIES.index("birch"))[pl]
            dark = np.where(birch, dark * (1.0 - 0.7 * np.clip(1.0 - hl / 0.9, 0.0, 1.0)), dark)
            col[low] = (col[low] * (1.0 - moss) + moss * _rgb(0.25, 0.35, 0.12)) * dark[:, None]
        return col.astype(np.float32, copy=False)

    def _bark_mip(self, species: int, level: int) -> np.ndarray:
        key = (species, level)
        if key not in self._bark_mips:
            tex = self._bark[species]
            if level > 0:
                tex = _blur_wrap(tex, 2 ** level + 1)
            self._bark_mips[key] = np.ascontiguousarray(tex).reshape(-1, 3)
        return self._bark_mips[key]
