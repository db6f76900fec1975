"""Foliage sprite templates, the distant-forest profile and the per-(seed, style) texture set."""

from __future__ import annotations

import functools
import math
from typing import Any

import cv2
import numpy as np

from edge.sim.render.common import _CONE, _FLAT, _N_VARIANTS, _ROUND, _SPECIES, _SPRITE
from edge.sim.render.style import RenderStyle
from edge.sim.render.textures import _bark_texture, _fbm, _fft_noise, _ground_texture, _stable_rng


def _sprite_template(rng: np.random.Generator, shape: int, coverage: float) -> np.ndarray:
    """A foliage sprite (S, S, 6): coverage field (> 0 where leaves), front-surface depth
    offset (units of the horizontal semi-axis), camera-frame normal (3) and leaf shading, for
    a unit ellipsoid seen face-on: round clump, conifer cone (apex up) or flat umbrella."""
    n = _SPRITE
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    x = (xx + 0.5) / n * 2.0 - 1.0
    y = (yy + 0.5) / n * 2.0 - 1.0                     # y down, -1 at the top
    leaf = _fbm(rng, (n, n), 3.0, octaves=4, gain=0.7)
    shade = 0.8 + 0.2 * _fbm(rng, (n, n), 4.0, octaves=3)
    ang = np.arctan2(y, x)
    edge = 1.0 + 0.1 * _fft_noise(rng, (1, 256), 1.0, 6.0)[0][((ang / (2 * math.pi) + 0.5)
                                                                * 255).astype(int)]
    if shape == _CONE:
        v = (y + 1.0) / 2.0                            # 0 apex .. 1 base
        tiers = 0.78 + 0.22 * ((v * 9.0 + 0.3 * leaf) % 1.0)
        half_w = np.clip(v, 0.0, 1.0) ** 0.95 * tiers
        m = np.abs(x) / np.maximum(half_w, 1e-3)
        base_edge = 0.86 + 0.12 * _fft_noise(rng, (1, n), 1.0, 3.0)[0][None, :]
        m = np.where(v > base_edge, 2.0, m)
        zf = np.sqrt(np.clip(1.0 - m * m, 0.0, 1.0)) * np.maximum(half_w, 0.05)
        nrm = np.stack([x / np.maximum(half_w, 1e-3) * 0.8, -0.3 * np.ones_like(x), -zf], -1)
    else:
        m = np.hypot(x, y) / edge
        zf = np.sqrt(np.clip(1.0 - m * m, 0.0, 1.0))
        nrm = np.stack([x, y, -zf], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True) + 1e-6
    dens = coverage * np.clip(1.0 - m * m, 0.0, 1.0) ** 0.3
    q = np.sort(leaf.ravel())
    thr = q[(np.clip(dens, 0.0, 0.999) * (q.size - 1)).astype(int)]
    cover = np.where(m < 1.0, thr - leaf, -1.0).astype(np.float32)   # > 0: leaves
    return np.concatenate([cover[..., None], zf[..., None], nrm, shade[..., None]],
                          axis=-1).astype(np.float32)


def _wall_profile(rng: np.random.Generator, st: RenderStyle) -> dict[str, np.ndarray]:
    """The distant forest as a function of azimuth (8192 samples): trunk coverage, treeline
    height above ground (m) and the height where crowns begin (m)."""
    nw = 8192
    xs = np.arange(nw, dtype=np.float32)
    trunks = np.zeros(nw, np.float32)
    top = np.full(nw, 6.0, np.float32)
    n_trees = int(900 * (0.6 + 0.8 * st.clutter))
    centres = rng.uniform(0, nw, n_trees)
    widths = rng.uniform(1.0, 4.0, n_trees)
    heights = rng.uniform(8.0, 16.0, n_trees)
    for c, wd, ht in zip(centres, widths, heights, strict=True):
        idx = np.arange(int(c - 60), int(c + 60)) % nw
        d = np.abs(xs[idx] - c)
        d = np.minimum(d, nw - d)
        trunks[idx] = np.maximum(trunks[idx], np.clip(1.5 - d / wd * 1.5, 0.0, 1.0))
        top[idx] = np.maximum(top[idx], ht - d * 0.5)                  # conical tops
    base = (top * 0.35 + 1.5 * _fft_noise(rng, (1, nw), 1.0, 20.0)[0]).astype(np.float32)
    return {"wall_trunks": trunks, "wall_top": top, "wall_base": base,
            "wall_noise": _fbm(rng, (256, 256), 2.0, octaves=3)}


@functools.lru_cache(maxsize=4)
def _texture_set(seed: int, style: RenderStyle) -> dict[str, Any]:
    """All procedural textures of one (seed, style), made once and shared read-only."""
    rng = _stable_rng(seed, 0x7E47)
    st = style
    out: dict[str, Any] = {"bark": [_bark_texture(rng, sp, st) for sp in _SPECIES]}
    ground = [_ground_texture(rng, st)]
    for _ in range(3):             # mip pyramid: each level halves the tile (2x2 block means)
        g = ground[-1]
        ground.append(cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2),
                                 interpolation=cv2.INTER_AREA))
    out["ground"] = ground
    albedo = ground[0].reshape(-1, 3).mean(axis=0).astype(np.float32) / 255.0
    out["floor_far"] = albedo * np.float32(0.66 * (st.ambient + 0.35 * st.sun_strength
                                                    * st.canopy_gaps))
    out["clouds"] = _fbm(rng, (512, 512), 30.0, octaves=5)
    out["macro"] = _fbm(rng, (256, 256), 6.0, octaves=4)          # 1 px = 2 m ground tint
    dapple = _fbm(rng, (512, 512), 9.0, octaves=4)               # canopy light, 1 px = 0.1 m
    thr = np.quantile(dapple, 1.0 - st.canopy_gaps)
    out["dapple_lit"] = np.clip((dapple - thr) * 2.5 + 0.5, 0.0, 1.0).astype(np.float32)
    out.update(_wall_profile(rng, st))
    cover = float(np.clip(st.crown_density, 0.05, 0.97))
    out["templates"] = [_sprite_template(rng, sh, cover if sh != _FLAT else 0.8)
                        for sh in (_ROUND, _CONE, _FLAT) for _ in range(_N_VARIANTS)]
    return out

