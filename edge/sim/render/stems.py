"""Stems: analytic ray cast of their outlines, bark shading."""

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
    _STEM_SPHERES,
    _Buffer,
    _RadiusTable,
    _rows_view,
    _StemLook,
    _take_rows,
)
from edge.sim.render.lens import _xf
from edge.sim.render.textures import _blur_wrap, _rgb, _stable_rng


class StemsMixin:
    """Stems: analytic ray cast of their outlines, bark shading.

    Mixed into ``CameraRenderer``.
    """

    def _init_stems(self) -> None:
        st = self.style
        mix = np.asarray(st.species_mix, np.float64)
        mix = mix / mix.sum() if mix.sum() > 0 else np.full(4, 0.25)
        looks: list[_StemLook] = []
        for stem in self.scene.stems:
            trng = _stable_rng(self.seed, int(stem.tree_id), 0x57E)
            sp = int(trng.choice(4, p=mix))
            a0 = np.asarray(stem.axis_at(np.array([0.0])), np.float64).reshape(3)
            a1 = np.asarray(stem.axis_at(np.array([1.0])), np.float64).reshape(3)
            axis = (a1 - a0) / np.linalg.norm(a1 - a0)
            hs = np.linspace(0.0, float(stem.height_m), 64)
            r_bound = float(np.max(np.asarray(stem.max_radius(hs)))) * 1.02 + 1e-3
            circ = 2 * math.pi * float(stem.dbh_cm) / 200.0
            n_wrap = max(1, round(circ / (_BARK_TILE_M[1] * st.bark_texture_scale)))
            tint = np.exp(trng.normal(0.0, 0.08, 3) + trng.normal(0.0, 0.1)).astype(np.float32)
            looks.append(_StemLook(sp, tint, n_wrap, axis, a0, float(axis[2]), r_bound,
                                   float(stem.height_m) * 0.97, float(trng.uniform(1.2, 2.0))))
        self._looks = looks
        self._radius_tables = {int(stem.tree_id): _RadiusTable(stem, look.top_h)
                               for stem, look in zip(self.scene.stems, looks, strict=True)}
        self._stem_bases = (np.stack([lk.base for lk in looks]) if looks
                            else np.zeros((0, 3)))
        k = _STEM_SPHERES
        self._sph_s = np.zeros((len(looks), k))
        self._sph_r = np.zeros((len(looks), k))
        self._sph_rc = np.zeros((len(looks), k))     # outline radius bound of each segment
        sub = np.linspace(-0.5, 0.5, 9)
        for i, (stem, look) in enumerate(zip(self.scene.stems, looks, strict=True)):
            s_ax = np.linspace(-1.0, look.top_h, k) / look.cos_lean     # axial coordinates (m)
            step = float(s_ax[1] - s_ax[0])
            hs = np.clip((s_ax[:, None] + step * sub[None, :]) * look.cos_lean, 0.0, None)
            r_seg = np.asarray(stem.max_radius(hs), np.float64).max(axis=1) * 1.02 + 1e-3
            self._sph_s[i] = s_ax
            self._sph_r[i] = np.sqrt(r_seg ** 2 + (0.5 * step) ** 2)
            self._sph_rc[i] = r_seg
        self._init_stem_arrays()
        first = self._stem_bases[:, None, :] + self._sph_s[:, :1, None] * self._st_axis[:, None]
        last = self._stem_bases[:, None, :] + self._sph_s[:, -1:, None] * self._st_axis[:, None]
        self._st_ball_c = 0.5 * (first[:, 0] + last[:, 0])  # a ball around each sphere chain
        self._st_ball_r = (0.5 * np.abs(self._sph_s[:, -1] - self._sph_s[:, 0])
                           + self._sph_r.max(axis=1, initial=0.0)) * 1.001 + 1e-6
        self._pinhole = not np.any(self._dist != 0.0)    # rows of pixels are planes of rays
        self._ray_norm_max = float(np.sqrt(1.0 + ((max(self.calib.cx, self._w - self.calib.cx)
                                                   + 1.0) / self.calib.fx) ** 2
                                           + ((max(self.calib.cy, self._h - self.calib.cy)
                                               + 1.0) / self.calib.fy) ** 2))

    def _init_stem_arrays(self) -> None:
        """Per-stem parameters as arrays (scene order) and all radius tables and bark mips
        concatenated, so that all stems of a frame are cast in one vectorised pass."""
        looks, stems = self._looks, self.scene.stems
        n = len(looks)
        self._st_axis = np.array([lk.axis_dir for lk in looks], np.float64).reshape(n, 3)
        self._st_cos = np.array([lk.cos_lean for lk in looks], np.float32)
        self._st_top = np.array([lk.top_h for lk in looks], np.float32)
        self._st_rb = np.array([lk.r_bound for lk in looks], np.float64)
        self._st_wrap = np.array([lk.n_wrap for lk in looks], np.float32)
        self._st_tint = np.array([lk.tint for lk in looks], np.float32).reshape(n, 3)
        self._st_moss = np.array([lk.moss_side for lk in looks], np.float32)
        self._st_species = np.array([lk.species for lk in looks], np.int32)
        self._st_height = np.array([float(s.height_m) for s in stems], np.float32)
        self._st_id = np.array([int(s.tree_id) for s in stems], np.int32)
        tables = [self._radius_tables[int(s.tree_id)] for s in stems]
        sizes = np.array([tb._flat.size for tb in tables], np.int64)
        self._rt_flat = (np.concatenate([tb._flat for tb in tables]) if tables
                         else np.zeros(1, np.float32))
        self._rt_off = (np.cumsum(sizes) - sizes).astype(np.int32)
        self._rt_rows = np.array([tb._rows for tb in tables], np.float32)
        self._rt_nfine = tables[0]._n_fine if tables else 0
        self._bark_all = np.concatenate([self._bark_mip(sp, lv) for sp in range(len(_SPECIES))
                                         for lv in range(3)])

    def _draw_stems(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray,
                    R: np.ndarray) -> dict[int, tuple[int, int, int, int]]:
        """Ray-cast the stems near to far, each only inside the union of the screen boxes of
        its bounding-sphere chain (per row; with an undistorted lens trimmed to what may meet
        its bounding cylinder); returns the drawn stems' boxes by tree_id."""
        stems = self.scene.stems
        if not stems:
            return {}
        bases = self._stem_bases
        rng_2d = np.hypot(bases[:, 0] - o[0], bases[:, 1] - o[1])
        keep = np.flatnonzero(rng_2d < self._max_range)
        keep = keep[self._stems_in_view(keep, R, o)]
        if keep.size == 0:
            return {}
        axes = self._st_axis[keep]
        centres = bases[keep][:, None, :] + self._sph_s[keep][..., None] * axes[:, None, :]
        radii = self._sph_r[keep]
        r_cyl = self._sph_rc[keep]
        m, k = radii.shape
        sb, unsure = self._proj_boxes(centres.reshape(m * k, 1, 3), radii.reshape(m * k, 1), R, o)
        sb = self._clip_boxes(sb).reshape(m, k, 4)
        unsure = unsure.reshape(m, k)
        good = (sb[..., 2] > sb[..., 0]) & (sb[..., 3] > sb[..., 1]) & ~unsure
        tiles: dict[int, np.ndarray | None] = {}     # stems whose unsure spheres may show
        for j in np.flatnonzero(unsure.any(axis=1)).tolist():
            hit = self._tile_hits(centres[j][unsure[j]], radii[j][unsure[j]], R, o)
            if hit is None or hit.any():
                tiles[j] = hit
        tiled = np.zeros(m, bool)
        tiled[list(tiles)] = True
        spans = self._row_spans(sb, good & ~tiled[:, None], r_cyl, axes, bases[keep], o, R)
        parts = []
        for j in np.argsort(rng_2d[keep]):                   # near to far
            i = int(keep[j])
            if tiled[j]:
                flat, r_pix, box = self._tile_pixels(sb[j][good[j]], tiles[int(j)],
                                                     self._looks[i].r_bound)
            else:
                flat, r_pix, box = spans[j]
            if flat is not None and flat.size:
                parts.append((i, flat, r_pix, box))
        if not parts:
            return {}
        won = self._cast_stems(fb, rot, o, parts)
        return {int(self._st_id[parts[k][0]]): parts[k][3] for k in won}

    def _stems_in_view(self, idx: np.ndarray, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """Which stems ``idx`` may show in the image: a sphere around each stem's whole
        sphere chain is in front of the camera and within the widest ray angle (a stem that
        fails cannot be hit by any pixel ray, so dropping it changes no pixel)."""
        ctr, rad = self._st_ball_c[idx], self._st_ball_r[idx]
        pc = (ctr - o) @ R
        dist = np.linalg.norm(pc, axis=1)
        off_axis = np.arccos(np.clip(pc[:, 2] / np.maximum(dist, 1e-9), -1.0, 1.0))
        ang_r = np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0.0, 1.0))
        out = (dist > rad) & (off_axis - ang_r > self._fov_max)
        return ~(out | (pc[:, 2] + rad < _NEAR_M))

    def _tile_pixels(self, bx: np.ndarray, hit: np.ndarray | None, r_bound: float
                     ) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
        """Flat pixel indices (full image) that a stem with unsure spheres (spheres whose box
        cannot be projected) may cover: the union of its good sphere boxes ``bx`` (B, 4) and
        the tiles ``hit`` (``_tile_hits``) its unsure spheres may cover, with the stem's
        radius bound at each, and their bounding box."""
        tiles = self._tile_mask(hit)
        ys, xs = np.nonzero(tiles.any(axis=1))[0], np.nonzero(tiles.any(axis=0))[0]
        hull = np.concatenate([bx, [[xs[0], ys[0], xs[-1] + 1, ys[-1] + 1]]])
        x0, y0 = int(hull[:, 0].min()), int(hull[:, 1].min())
        x1, y1 = int(hull[:, 2].max()), int(hull[:, 3].max())
        mask = tiles[y0:y1, x0:x1].copy()
        for b0, b1, b2, b3 in bx.tolist():
            mask[b1 - y0:b3 - y0, b0 - x0:b2 - x0] = True
        ys, xs = np.nonzero(mask)
        flat = (ys + y0) * self._w + (xs + x0)
        return flat, np.full(flat.size, r_bound, np.float32), (x0, y0, x1, y1)

    def _row_spans(self, sb: np.ndarray, good: np.ndarray, r_cyl: np.ndarray, axes: np.ndarray,
                   bases: np.ndarray, o: np.ndarray, R: np.ndarray
                   ) -> list[tuple[Any, Any, tuple[int, int, int, int]]]:
        """Candidate pixels of M stems at once from their sphere boxes ``sb`` (M, K, 4) where
        ``good`` (M, K): per stem and image row, the hull of the boxes of the spheres that
        cover the row, with the largest outline-radius bound ``r_cyl`` (M, K) of those
        spheres (a pixel where the stem is hit at some height lies in the box of the sphere
        around that height); with an undistorted lens trimmed to what may meet the bounding
        cylinder of that radius (``_trim_rows``). Returns per stem (flat pixel indices in
        row-major order, radius bound at each, the boxes' bounding box), or (None, None, _)
        without good boxes."""
        m = sb.shape[0]
        h, w = self._h, self._w
        out: list[tuple[Any, Any, tuple[int, int, int, int]]] = [(None, None, (0, 0, 0, 0))] * m
        jj, ii = np.nonzero(good)
        if jj.size == 0:
            return out
        bx = sb[jj, ii]
        n_rows = bx[:, 3] - bx[:, 1]
        owner = np.repeat(np.arange(bx.shape[0]), n_rows)
        start = np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
        key = (jj * h + bx[:, 1])[owner] + (np.arange(owner.size) - start)   # stem x row
        lo = np.full(m * h, w, np.int64)
        hi = np.zeros(m * h, np.int64)
        rr = np.zeros(m * h, np.float32)
        np.minimum.at(lo, key, bx[owner, 0])
        np.maximum.at(hi, key, bx[owner, 2])
        np.maximum.at(rr, key, r_cyl[jj, ii].astype(np.float32)[owner])
        sel = np.flatnonzero(hi > lo)                        # (stem, row) pairs with pixels
        stem, row = sel // h, sel % h
        lo, hi, rr = lo[sel], hi[sel], rr[sel]
        if self._pinhole:
            # each stem's frame across its axis in the camera frame: e1 from the axis towards
            # the camera, e2 = u x e1, and the camera's distance from the axis
            wv = o[None, :] - bases
            wp = wv - np.einsum("ij,ij->i", wv, axes)[:, None] * axes
            dist = np.linalg.norm(wp, axis=1)
            e1 = wp / np.maximum(dist, 1e-12)[:, None]
            e2 = np.cross(axes, e1)
            lo, hi = self._trim_rows(row, lo, hi, rr.astype(np.float64), (e1 @ R)[stem],
                                     (e2 @ R)[stem], dist[stem])
        n = hi - lo
        first = (row * w + lo) - (np.cumsum(n) - n)
        flat = np.repeat(first, n) + np.arange(int(n.sum()))
        r_pix = np.repeat(rr, n)
        ends = np.cumsum(np.bincount(stem, n, m).astype(np.int64))
        big = np.iinfo(np.int64).max
        x0 = np.where(good, sb[..., 0], big).min(axis=1)
        y0 = np.where(good, sb[..., 1], big).min(axis=1)
        x1 = np.where(good, sb[..., 2], -1).max(axis=1)
        y1 = np.where(good, sb[..., 3], -1).max(axis=1)
        for j in np.flatnonzero(good.any(axis=1)).tolist():
            a, b = (int(ends[j - 1]) if j else 0), int(ends[j])
            out[j] = (flat[a:b], r_pix[a:b], (int(x0[j]), int(y0[j]), int(x1[j]), int(y1[j])))
        return out

    def _trim_rows(self, v: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: np.ndarray,
                   e1c: np.ndarray, e2c: np.ndarray, dist: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Pixel spans [lo, hi) of image rows ``v`` (N,) (undistorted lens only) trimmed at
        both ends to what may pass ``_cast_stems``' bounding-cylinder test (radius ``r`` (N,)
        m) with a hit in front of the camera; ``e1c``, ``e2c`` (N, 3) and ``dist`` (N,) m
        give each row's stem (see ``_row_spans``). Returns the trimmed spans (hi >= lo).

        Across the axis a ray d meets the cylinder iff |d.e2| sqrt(c0 - r^2) < |d.e1| r (c0 =
        dist^2): between two planes through the camera, with unit normals n1, n2; the hit is
        in front only if d.e1 < 0. Along a row of a pinhole camera n.d is linear in u, so the
        pixels where both n1.d and n2.d exceed a margin (of the same sign), or d.e1 does, form
        intervals; they are cut off the span's ends. The margin (2 mrad on unit rays) covers
        the float32 rounding of the per-pixel test, so a cut pixel would have produced no hit.
        """
        cal = self.calib
        m = 2e-3 * self._ray_norm_max                     # n.d > m |d| for every pixel ray
        live = dist > 1e-6
        inv = 1.0 / np.where(live, dist, 1.0)
        s = np.sqrt(np.maximum(dist * dist - r * r, 0.0)) * inv
        rn = r * inv
        yv = (v - cal.cy) / cal.fy
        lo_f, hi_f = lo.astype(np.float64), hi.astype(np.float64)

        def cut(nrm: np.ndarray, sign: float) -> tuple[np.ndarray, np.ndarray]:
            """Open u-interval per row where sign * nrm.d > m."""
            beta = nrm[:, 0] * (sign / cal.fx)
            alpha = (nrm[:, 2] - nrm[:, 0] * (cal.cx / cal.fx) + nrm[:, 1] * yv) * sign
            with np.errstate(divide="ignore", invalid="ignore"):
                root = (m - alpha) / beta
            inside = alpha > m                            # beta == 0: all or nothing
            c = np.where(beta > 0, root, np.where((beta < 0) | inside, -np.inf, np.inf))
            d = np.where(beta < 0, root, np.where((beta > 0) | inside, np.inf, -np.inf))
            return c, d

        n1 = s[:, None] * e2c - rn[:, None] * e1c
        n2 = s[:, None] * e2c + rn[:, None] * e1c
        spans = []
        for sign in (1.0, -1.0):                           # both beyond the planes' margin
            c1, d1 = cut(n1, sign)
            c2, d2 = cut(n2, sign)
            spans.append((np.maximum(c1, c2), np.minimum(d1, d2)))
        spans.append(cut(e1c, 1.0))                        # hits behind the camera
        for c, d in spans:
            # the pixels u with c < u < d are cut when they reach an end of the span
            first_in = np.clip(np.floor(c + 0.01) + 1.0, -1.0, self._w + 1.0)
            last_in = np.clip(np.ceil(d - 0.01) - 1.0, -2.0, self._w + 0.0)
            ok = live & (first_in <= last_in)
            left = ok & (first_in <= lo_f) & (last_in >= lo_f)
            right = ok & (last_in >= hi_f - 1) & (first_in <= hi_f - 1)
            all_cut = left & right
            lo_f = np.where(left, last_in + 1.0, lo_f)
            hi_f = np.where(right & ~left, first_in, hi_f)
            hi_f = np.where(all_cut, lo_f, hi_f)
        return lo_f.astype(np.int64), np.maximum(hi_f, lo_f).astype(np.int64)

    def _cast_stems(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray,
                    parts: list[tuple[int, np.ndarray, np.ndarray, Any]]) -> np.ndarray:
        """Ray-cast all stems at once: ``parts`` holds (stem index, flat pixel indices, radius
        bound per pixel, box) per stem; writes the nearest stem surface where it beats the
        buffer's depth and returns the indices into ``parts`` of the stems that won pixels.

        Each ray meets the stem's bounding cylinder first (radius ``r_pix``); then, twice, the
        cylinder of the outline radius at the current hit's polar angle and height is
        intersected again (a fixed-point iteration on ``Stem.radius``).
        """
        depth = fb.depth.reshape(-1)
        ids = np.array([p[0] for p in parts], np.int64)
        u = self._st_axis[ids]
        w = o[None, :] - self._stem_bases[ids]
        wu = np.einsum("ij,ij->i", w, u)
        wp = w - wu[:, None] * u                          # camera offset across each axis
        c0 = np.einsum("ij,ij->i", wp, wp)
        t_lo = np.maximum(np.sqrt(c0) - self._st_rb[ids], 0.0)   # no hit is nearer than this
        u32, wp32 = u.astype(np.float32), wp.astype(np.float32)     # C-contiguous (K, 3)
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
        dd = _xf(ry, rot)
        u_ph = _take_rows(u32, ph)                           # row gathers (see _rows_view)
        q = u_ph
        q *= -du[:, None]
        q += dd
        q *= t_hit[:, None]
        q += _take_rows(wp32, ph)
        theta = np.arctan2(q[:, 1], q[:, 0])
        inv = np.sqrt(np.einsum("ij,ij->i", q, q))
        inv += np.float32(1e-9)
        np.divide(np.float32(1.0), inv, out=inv)
        nrm = q * inv[:, None]
        col = self._bark_colours(ids[ph], ph, theta, hgt, t_hit)
        p = o.astype(np.float32) + t_hit[:, None] * dd
        col *= self._light(p, nrm, dd, ground=False)[:, None]
        # the depth at ``out`` already holds t_hit (written in the loop above)
        shaded = np.ascontiguousarray(self._haze(col, t_hit, hgt), np.float32)
        _rows_view(fb.colour)[out] = _rows_view(shaded)
        fb.instance.reshape(-1)[out] = self._st_id[ids[ph]]
        return np.unique(ph)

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

    def _bark_colours(self, sid: np.ndarray, part: np.ndarray, theta: np.ndarray,
                      hgt: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bark colour (N, 3) of stems ``sid`` (scene indices; ``part``: their index in this
        frame's batch) at polar angles theta, heights hgt and ranges t: the species' tile at
        the mip level of each stem's mean footprint, tinted, with flaky pine tops, moss on
        one side and a darkened base."""
        th, tw = _BARK_TILE
        sc = self.style.bark_texture_scale
        cu = ((theta * np.float32(1 / (2 * math.pi)) + np.float32(0.5)) * self._st_wrap[sid]
              * tw).astype(np.int32)
        cu &= tw - 1                                  # == % tw (a power of two), cheaper
        cv = (np.maximum(hgt, 0.0) * np.float32(th / (_BARK_TILE_M[0] * sc))
              ).astype(np.int32)
        cv &= th - 1
        texel_m = _BARK_TILE_M[0] * sc / th
        n_part = int(part.max()) + 1
        mean_t = np.bincount(part, t, n_part) / np.maximum(np.bincount(part, None, n_part), 1)
        footprint = mean_t / self.calib.fx / texel_m
        level = np.clip(np.rint(np.log2(np.maximum(footprint, 1e-3)) * 0.8), 0, 2).astype(np.int32)
        base = (self._st_species[sid] * 3 + level[part]) * (th * tw)
        col = _take_rows(self._bark_all, base + cv * tw + cu)
        col *= _take_rows(self._st_tint, sid)
        height = self._st_height[sid]
        k = np.flatnonzero((self._st_species[sid] == _SPECIES.index("pine"))
                           & (hgt > 0.45 * height))  # thin, orange-red flaky bark up the stem
        if k.size:
            a = np.clip((hgt[k] - 0.45 * height[k]) / 3.0, 0.0, 1.0)[:, None]
            c = col[k]
            pk = part[k]
            mean_c = (np.bincount(pk, c.sum(axis=1), n_part)
                      / np.maximum(3 * np.bincount(pk, None, n_part), 1)).astype(np.float32)
            col[k] = c * (1.0 - a) + a * _rgb(0.70, 0.42, 0.26) * (
                0.75 + 0.5 * c / mean_c[pk, None])
        low = np.flatnonzero(hgt < 1.4)  # moss on one side, soil-darkened base
        if low.size:
            hl = hgt[low]
            moss = np.clip(np.cos(theta[low] - self._st_moss[sid[low]]) - 0.2, 0.0, None)
            moss = (moss * np.clip(1.0 - hl / 1.4, 0.0, 1.0) * 0.7)[:, None]
            dark = 1.0 - np.clip(1.0 - hl / 0.25, 0.0, 1.0) * 0.4
            birch = self._st_species[sid[low]] == _SPECIES.index("birch")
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
