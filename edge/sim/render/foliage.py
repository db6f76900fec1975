"""Crowns, shrubs and ground clutter as lit depth sprites."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from edge.sim.render.common import _CONE, _FLAT, _N_VARIANTS, _ROUND, _SPECIES, _Buffer, _StemLook
from edge.sim.render.lens import _xf
from edge.sim.render.textures import _hsv_adjust, _rgb, _stable_rng


class FoliageMixin:
    """Crowns, shrubs and ground clutter as lit depth sprites.

    Mixed into ``CameraRenderer``.
    """

    def _init_foliage(self, rng: np.random.Generator) -> None:
        """Foliage clumps (crowns, shrubs, clutter) as sprite ellipsoids: centres (M, 3) site
        ENU, horizontal/vertical semi-axes (M,) m, colour (M, 3), shape and variant (M,)."""
        st = self.style
        clumps: list[tuple[np.ndarray, float, float, np.ndarray, int, bool]] = []
        stems = self.scene.stems
        if st.crown_density > 0.0 and stems:
            xy = self._stem_bases[:, :2]
            if len(stems) > 1:
                dd = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
                np.fill_diagonal(dd, np.inf)
                nn = dd.min(axis=1)
            else:
                nn = np.array([6.0])
            for stem, look, spacing in zip(stems, self._looks, nn, strict=True):
                clumps.extend(self._crown(stem, look, float(spacing)))
        for shrub in getattr(self.scene, "shrubs", ()):
            c = np.asarray(shrub.center_enu, np.float64)
            srng = _stable_rng(self.seed, int(abs(c[0]) * 1000), int(abs(c[1]) * 1000), 0x5B)
            r, hh = float(shrub.radius_m), float(shrub.height_m) / 2.0
            col = _hsv_adjust(_rgb(0.27, 0.42, 0.14) * np.float32(srng.uniform(0.7, 1.2)),
                              st.foliage_hue_shift_deg + srng.uniform(-12, 12), 1.0, 1.0)
            clumps.append((c, r, hh, col, _ROUND, False))
            off = srng.normal(0.0, 0.3, 3) * np.array([r, r, 0.3 * hh])
            clumps.append((c + off, 0.6 * r, 0.6 * hh, col * np.float32(1.1), _ROUND, False))
        # camera-only low clutter (ferns, small bushes, below 0.5 m) in patches
        e0, e1, n0, n1 = self.scene.bounds
        lanes = np.asarray(getattr(self.scene, "lanes_north_m", ()), np.float64)
        half_w = float(getattr(self.scene, "corridor_half_width_m", 0.0))
        area = max((e1 - e0) * (n1 - n0), 1.0)
        n_patch = int(rng.poisson(st.clutter * area * 0.004))
        for _ in range(n_patch):
            k = 6
            pe = rng.uniform(e0, e1) + rng.normal(0.0, 1.2, k)
            pn = rng.uniform(n0, n1) + rng.normal(0.0, 1.2, k)
            if lanes.size:
                keep = np.min(np.abs(pn[:, None] - lanes[None, :]), axis=1) > half_w + 0.3
                pe, pn = pe[keep], pn[keep]
            pz = np.asarray(self.scene.terrain.height(pe, pn), np.float64).reshape(-1)
            col = _hsv_adjust(_rgb(0.32, 0.47, 0.16) * np.float32(rng.uniform(0.7, 1.25)),
                              st.foliage_hue_shift_deg + rng.uniform(-25, 12), 1.0, 1.0)
            for i in range(pe.size):
                rad, hgt = float(rng.uniform(0.15, 0.45)), float(rng.uniform(0.12, 0.35))
                clumps.append((np.array([pe[i], pn[i], pz[i] + 0.3 * hgt]), rad, hgt, col,
                               _FLAT if rng.random() < 0.5 else _ROUND, False))
        m = len(clumps)
        self._fol_c = np.array([c[0] for c in clumps]).reshape(m, 3)
        self._fol_rh = np.array([c[1] for c in clumps], np.float64)
        self._fol_rv = np.array([c[2] for c in clumps], np.float64)
        self._fol_col = np.array([c[3] for c in clumps], np.float32).reshape(m, 3)
        shape = np.array([c[4] for c in clumps], np.int64)
        self._fol_tpl = shape * _N_VARIANTS + rng.integers(0, _N_VARIANTS, m)
        self._fol_crown = np.array([c[5] for c in clumps], bool)
        self._tpl_parts = [self._template_parts(tpl) for tpl in self._templates]

    def _template_parts(self, tpl: np.ndarray) -> tuple[np.ndarray, ...]:
        """The sun-independent parts of ``_shade_template`` for one sprite template: normals
        (S, S, 3), ambient light and sun factor (S, S), leaf shading (S, S) and an (S, S, 3)
        output with coverage and depth offset filled in."""
        st = self.style
        nrm = np.ascontiguousarray(tpl[..., 2:5])
        top = np.clip(-nrm[..., 1] * 0.5 + 0.5, 0.0, 1.0)            # y down: -y is up
        base = np.empty((*tpl.shape[:2], 3), np.float32)
        base[..., 1] = tpl[..., 0]
        base[..., 2] = tpl[..., 1]
        return (nrm, st.ambient * (0.45 + 0.45 * top), 0.4 + 0.6 * top,
                np.ascontiguousarray(tpl[..., 5]), base)

    def _crown(self, stem: Any, look: _StemLook,
               spacing: float) -> list[tuple[np.ndarray, float, float, np.ndarray, int, bool]]:
        """Foliage clumps of one tree's crown, shaped by its species look."""
        st = self.style
        trng = _stable_rng(self.seed, int(stem.tree_id), 0xC0)
        sp = _SPECIES[look.species]
        cb, top = float(stem.crown_base_m), float(stem.height_m)
        length = max(top - cb, 1.0)
        r_max = float(np.clip(0.6 * spacing, 1.0, 5.0)) * float(trng.uniform(0.85, 1.15))
        base_col = {"beech": (0.30, 0.45, 0.14), "pine": (0.20, 0.31, 0.12),
                    "spruce": (0.12, 0.22, 0.11), "birch": (0.36, 0.48, 0.16)}[sp]
        col = _hsv_adjust(_rgb(*base_col) * np.float32(trng.uniform(0.8, 1.15)),
                          st.foliage_hue_shift_deg + trng.uniform(-8, 8), 1.0, 1.0)
        out = []
        if sp == "spruce":        # one cone from the crown base to the top
            centre = np.asarray(stem.axis_at(np.array([cb + 0.5 * length])))[0]
            out.append((centre, 0.75 * r_max + 0.4, 0.5 * length * 1.04, col, _CONE, True))
            return out
        if sp == "pine":          # a flat-topped, patchy crown in the upper part
            k, f = 3, 0.55 + 0.4 * trng.uniform(0.0, 1.0, 3)
            rad, shape, vr = r_max * trng.uniform(0.5, 0.8, k), _FLAT, 0.55
        else:                     # broadleaf: a few large clumps
            k, f = 4, 0.35 + 0.5 * trng.uniform(0.0, 1.0, 4)
            rad, shape, vr = r_max * trng.uniform(0.55, 0.85, k), _ROUND, 0.8
        axis = np.asarray(stem.axis_at(cb + f * length), np.float64)
        ang = trng.uniform(0, 2 * math.pi, k)
        spread = (r_max - rad) * 0.7
        for i in range(k):
            c = axis[i] + spread[i] * np.array([math.cos(ang[i]), math.sin(ang[i]), 0.0])
            out.append((c, float(rad[i]), float(rad[i] * vr), col * np.float32(
                trng.uniform(0.9, 1.1)), shape, True))
        return out

    def _draw_foliage(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray, R: np.ndarray) -> None:
        """Crowns, shrubs and clutter as depth sprites into the half-resolution buffer.

        Each clump is an ellipsoid drawn as a leafy sprite (coverage with open gaps, a
        per-pixel depth of the ellipsoid's front surface, lit from the sun's direction).
        """
        if self._fol_c.shape[0] == 0:
            return
        st = self.style
        pc = (self._fol_c - o) @ R                                     # camera frame (M, 3)
        dist = np.linalg.norm(pc, axis=1)
        rh, rv = self._fol_rh, self._fol_rv
        keep = (pc[:, 2] > rh + 0.3) & (dist < self._max_range)
        lim = np.cos(np.clip(self._fov_max + np.arcsin(np.clip(
            np.maximum(rh, rv) / np.maximum(dist, 1e-6), 0.0, 1.0)), 0.0, math.pi))
        keep &= pc[:, 2] / np.maximum(dist, 1e-6) > lim
        idx = np.flatnonzero(keep)
        if idx.size == 0:
            return
        up_cam = R.T @ np.array([0.0, 0.0, 1.0])
        pts = np.stack([pc[idx], pc[idx] + rh[idx, None] * np.array([1.0, 0.0, 0.0]),
                        pc[idx] - rv[idx, None] * up_cam], axis=1)
        u, v, ok = self._project(pts)
        ok = ok.all(axis=1)
        cu, cvv = u[:, 0] / 2.0 - 0.25, v[:, 0] / 2.0 - 0.25            # half-res pixels
        ru = np.abs(u[:, 1] - u[:, 0]) / 2.0
        rvp = np.hypot(u[:, 2] - u[:, 0], v[:, 2] - v[:, 0]) / 2.0
        sun_cam = (R.T @ self._sun.astype(np.float64)).astype(np.float32)
        key = tuple(np.round(sun_cam / 0.04).astype(int).tolist())   # ~2 deg of sun direction
        shaded = self._shaded_cache.get(key)
        if shaded is None:
            sun_q = np.asarray(key, np.float32) * np.float32(0.04)
            shaded = [self._shade_template(parts, sun_q) for parts in self._tpl_parts]
            if len(self._shaded_cache) > 64:
                self._shaded_cache.clear()
            self._shaded_cache[key] = shaded
        hh, wh = fb.depth.shape
        fog = np.exp(-st.haze * dist[idx])
        air = self._haze_colour(self._fol_c[idx, 2] - self._z_ref) * (1.0 - fog[:, None])
        # per clump, as affine maps of the sprite's (light, coverage, offset) texels:
        # colour = light x clump colour x fog + air light; depth = distance - rh x offset
        maps = np.zeros((idx.size, 4, 4), np.float32)
        maps[:, :3, 0] = self._fol_col[idx] * fog[:, None]
        maps[:, :3, 3] = air
        maps[:, 3, 2] = -rh[idx]
        maps[:, 3, 3] = dist[idx]
        for j in np.argsort(-dist[idx]):                               # far to near
            if not ok[j] or ru[j] < 0.5 or rvp[j] < 0.5:
                continue
            i = int(idx[j])
            x0, x1 = math.floor(cu[j] - ru[j]), math.ceil(cu[j] + ru[j])
            y0, y1 = math.floor(cvv[j] - rvp[j]), math.ceil(cvv[j] + rvp[j])
            if x1 <= 0 or y1 <= 0 or x0 >= wh or y0 >= hh or x1 - x0 > 4 * wh:
                continue
            spr = cv2.resize(shaded[int(self._fol_tpl[i])], (x1 - x0, y1 - y0),
                             interpolation=cv2.INTER_LINEAR)
            sx0, sy0 = max(0, -x0), max(0, -y0)
            cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, wh), min(y1, hh)
            if sx0 or sy0 or cx1 - cx0 < x1 - x0 or cy1 - cy0 < y1 - y0:
                spr = np.ascontiguousarray(spr[sy0:sy0 + cy1 - cy0, sx0:sx0 + cx1 - cx0])
            mj = maps[j]
            t = cv2.transform(spr, mj[3:])
            dsub = fb.depth[cy0:cy1, cx0:cx1]
            win = (spr[..., 1] > 0.0) & (t < dsub)
            if not win.any():
                continue
            col = cv2.transform(spr, mj[:3])
            win8 = win.view(np.uint8)
            cv2.copyTo(col, win8, fb.colour[cy0:cy1, cx0:cx1])       # in place, masked
            cv2.copyTo(t, win8, dsub)

    def _shade_template(self, parts: tuple[np.ndarray, ...], sun_cam: np.ndarray) -> np.ndarray:
        """Per-frame lit sprite (S, S, 3): light factor, coverage, depth offset; ``parts``
        from ``_template_parts``."""
        nrm, amb, sun_fac, shade, base = parts
        lam = np.clip(_xf(nrm, sun_cam[None, :])[..., 0], 0.0, None)
        light = amb + self.style.sun_strength * lam * sun_fac
        light *= shade
        out = base.copy()
        out[..., 0] = light
        return out
