"""Stems: per-scene set-up (looks, radius tables, bounding-sphere chains) and the per-frame
drawing: view culling, candidate pixels, then the cast and shading (``stemcast``; the candidate
spans are in ``stemspans``)."""

from __future__ import annotations

import math

import numpy as np

from edge.sim.render.common import (
    _BARK_TILE_M,
    _NEAR_M,
    _SPECIES,
    _STEM_SPHERES,
    _Buffer,
    _RadiusTable,
    _StemLook,
)
from edge.sim.render.stemcast import StemCastMixin
from edge.sim.render.stemspans import StemSpansMixin
from edge.sim.render.textures import _stable_rng


class StemsMixin(StemSpansMixin, StemCastMixin):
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
