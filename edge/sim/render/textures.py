"""Procedural periodic textures: noise, bark tiles per species, the forest-floor tile."""

from __future__ import annotations

import math

import cv2
import numpy as np
import scipy.fft

from edge.sim.render.common import _BARK_TILE, _GROUND_TILE
from edge.sim.render.style import RenderStyle


def _fft_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_rows: float,
               sigma_cols: float) -> np.ndarray:
    """Periodic Gaussian-filtered white noise, zero mean and unit standard deviation.

    ``sigma_rows``/``sigma_cols``: correlation lengths in pixels along rows (y) and columns (x).
    """
    white = rng.standard_normal(shape).astype(np.float32)
    k = np.float32(-2.0 * math.pi ** 2)
    fy = np.fft.fftfreq(shape[0]).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(shape[1]).astype(np.float32)[None, :]
    gain = (np.exp(k * (fy * np.float32(sigma_rows)) ** 2)
            * np.exp(k * (fx * np.float32(sigma_cols)) ** 2))
    # single-precision FFTs (scipy keeps float32; ~3x faster than numpy's float64 ones)
    spec = scipy.fft.rfft2(white)
    spec *= gain
    out = scipy.fft.irfft2(spec, s=shape)
    out -= out.mean()
    out /= out.std() + np.float32(1e-12)
    return out.astype(np.float32, copy=False)


def _fbm(rng: np.random.Generator, shape: tuple[int, int], sigma: float, octaves: int = 4,
         aniso: float = 1.0, gain: float = 0.55) -> np.ndarray:
    """Fractal sum of periodic noise octaves (sigma halves per octave), unit std."""
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for _ in range(octaves):
        out += amp * _fft_noise(rng, shape, sigma * aniso, sigma)
        sigma *= 0.5
        amp *= gain
    return out / (out.std() + 1e-12)


def _rgb(*c: float) -> np.ndarray:
    return np.array(c, np.float32)


def _hsv_adjust(rgb: np.ndarray, hue_deg: float, sat: float, val: float) -> np.ndarray:
    """Rotate hue and scale saturation/value of an (..., 3) float image in [0, 1]."""
    img = np.clip(rgb, 0.0, 1.0).astype(np.float32)
    shape = img.shape
    hsv = cv2.cvtColor(img.reshape(-1, 1, 3), cv2.COLOR_RGB2HSV).reshape(shape)
    hsv[..., 0] = (hsv[..., 0] + hue_deg) % 360.0
    hsv[..., 1] = np.clip(hsv[..., 1] * sat, 0.0, 1.0)
    hsv[..., 2] = hsv[..., 2] * val
    return cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(shape)


def _bark_texture(rng: np.random.Generator, species: str, style: RenderStyle) -> np.ndarray:
    """(rows, cols, 3) float32 periodic bark tile: rows along the height, cols around the stem."""
    shape = _BARK_TILE
    s = style.bark_texture_scale
    fine = _fbm(rng, shape, 3.0 * s, octaves=3)
    if species == "beech":
        base = _rgb(0.56, 0.56, 0.52)
        mottle = _fbm(rng, shape, 14.0 * s, octaves=3)
        rings = _fft_noise(rng, shape, 2.0, 40.0 * s)
        lichen = np.clip(_fbm(rng, shape, 10.0 * s, octaves=3) - 1.0, 0.0, None)[..., None]
        tex = base * (1.0 + 0.08 * mottle[..., None] + 0.04 * fine[..., None]
                      - 0.05 * np.abs(rings)[..., None])
        tex = tex * (1.0 - 0.4 * lichen) + lichen * 0.4 * _rgb(0.62, 0.68, 0.52)
    elif species == "pine":
        ridges = _fbm(rng, shape, 4.0 * s, octaves=3, aniso=6.0)
        plates = 1.0 - np.exp(-4.0 * ridges ** 2)               # dark furrows where ridges ~ 0
        cracks = np.exp(-8.0 * _fft_noise(rng, shape, 7.0 * s, 14.0 * s) ** 2)
        base = _rgb(0.48, 0.30, 0.22)
        tex = base * (0.45 + 0.6 * plates[..., None]) * (1.0 - 0.35 * cracks[..., None])
        tex = tex * (1.0 + 0.07 * fine[..., None])
    elif species == "spruce":
        scales = _fbm(rng, shape, 2.5 * s, octaves=3, aniso=1.6)
        blot = _fbm(rng, shape, 20.0 * s, octaves=2)
        base = _rgb(0.33, 0.27, 0.23)
        tex = base * (1.0 + 0.18 * scales[..., None] + 0.1 * blot[..., None])
        resin = np.clip(_fbm(rng, shape, 6.0 * s, octaves=2) - 2.2, 0.0, None)[..., None]
        tex = tex + resin * _rgb(0.3, 0.28, 0.22)
    else:  # birch: white with dark horizontal lenticels and black marks
        base = _rgb(0.86, 0.85, 0.80)
        lent = _fft_noise(rng, shape, 1.2, 10.0 * s)
        lenticels = np.clip(lent - 1.6, 0.0, None) * 1.5
        marks = np.clip(_fbm(rng, shape, 9.0 * s, octaves=3, aniso=0.6) - 1.3, 0.0, 1.0)
        tex = base * (1.0 + 0.04 * fine[..., None])
        dark = np.clip(lenticels + 1.6 * marks, 0.0, 0.9)[..., None]
        tex = tex * (1.0 - dark) + dark * _rgb(0.12, 0.11, 0.10)
    mean = tex.reshape(-1, 3).mean(axis=0)
    tex = mean + (tex - mean) * style.bark_contrast
    tex = _hsv_adjust(tex, style.bark_hue_shift_deg, style.bark_saturation, style.bark_brightness)
    return np.clip(tex, 0.01, 1.0).astype(np.float32)


def _ground_texture(rng: np.random.Generator, style: RenderStyle) -> np.ndarray:
    """(N, N, 3) uint8 periodic forest-floor tile (``_GROUND_TILE_M`` m square): leaf litter
    and needles, moss and grass patches, twigs."""
    n = _GROUND_TILE
    shape = (n, n)
    mix = np.asarray(style.ground_mix, np.float64)
    _, w_moss, w_grass = mix / max(float(mix.sum()), 1e-6)
    low = (n // 4, n // 4)
    patch = cv2.resize(_fbm(rng, low, 8.0, octaves=5), shape, interpolation=cv2.INTER_CUBIC)
    patch2 = cv2.resize(_fbm(rng, low, 10.0, octaves=4), shape, interpolation=cv2.INTER_CUBIC)
    fine = _fft_noise(rng, shape, 1.0, 1.0)
    # litter: overlapping leaves ~4-6 cm in several browns over dark humus (a palette index
    # per texel, later leaves over earlier ones; leaves shaded by the fine noise)
    palette = [(0.42, 0.32, 0.22), (0.33, 0.25, 0.17), (0.50, 0.40, 0.27), (0.38, 0.34, 0.28),
               (0.28, 0.21, 0.15)]
    lut = np.empty((len(palette) + 1, 3), np.float32)
    lut[0] = _rgb(0.22, 0.18, 0.13)
    idx = np.zeros(shape, np.uint8)
    for k, col in enumerate(palette, start=1):
        blob = _fft_noise(rng, shape, 3.5, 3.5)
        idx[blob > 1.0] = k
        lut[k] = _rgb(*col) * np.float32(rng.uniform(0.9, 1.1))
    gain = np.float32(1.0) + np.float32(0.10) * fine
    gain *= np.where(idx > 0, np.float32(1.0) + np.float32(0.12) * fine, np.float32(1.0))
    tex = lut[idx]
    tex *= gain[..., None]
    moss_n = _fft_noise(rng, shape, 1.5, 1.5)
    blade = _fft_noise(rng, shape, 2.2, 0.9) + 0.7 * _fft_noise(rng, shape, 0.9, 2.0)
    q_moss = np.quantile(patch, 1.0 - w_moss) if w_moss > 0.01 else np.inf
    q_grass = np.quantile(patch2, 1.0 - w_grass) if w_grass > 0.01 else np.inf
    a_moss = np.clip((patch - np.float32(q_moss)) * np.float32(4.0) + np.float32(0.5)
                     + np.float32(0.3) * moss_n, 0.0, 1.0)
    a_grass = np.clip((patch2 - np.float32(q_grass)) * np.float32(4.0) + np.float32(0.5)
                      + np.float32(0.3) * blade, 0.0, 1.0)
    # tex = tex * (1 - a) + colour * a, per layer, with the colours' own noise
    moss_v = (np.float32(1.0) + np.float32(0.35) * moss_n) * a_moss
    blade_k = np.float32(1.0) + np.float32(0.25) * blade
    bright = blade > 1.2
    keep = (np.float32(1.0) - a_moss)[..., None]
    tex *= keep
    tex += moss_v[..., None] * _rgb(0.24, 0.33, 0.12)
    tex *= (np.float32(1.0) - a_grass)[..., None]
    gv = blade_k * a_grass
    grass = gv[..., None] * _rgb(0.36, 0.41, 0.20)
    grass[bright] *= _rgb(1.2, 1.15, 0.95)
    tex += grass
    img = np.ascontiguousarray(np.clip(tex * 255.0, 0, 255).astype(np.uint8))
    # needles and twigs (drawn with wrap-around so the tile stays periodic)
    n_lines = int(1500 + 2500 * style.clutter)
    p0 = rng.uniform(0, n, (n_lines, 2))
    ang = rng.uniform(0, 2 * math.pi, n_lines)
    twig = rng.random(n_lines) < 0.15
    length = np.where(twig, rng.lognormal(math.log(40.0), 0.5, n_lines),
                      rng.uniform(4.0, 9.0, n_lines))
    for (x0, y0), a, ln, tw in zip(p0, ang, length, twig, strict=True):
        x1, y1 = x0 + ln * math.cos(a), y0 + ln * math.sin(a)
        base = (0.20, 0.15, 0.10) if tw else (0.45, 0.33, 0.20)
        col = tuple(float(c) * 255.0 * rng.uniform(0.7, 1.3) for c in base)
        thick = 2 if tw and rng.random() < 0.5 else 1
        shifts_x = [0] + ([-n] if max(x0, x1) > n else []) + ([n] if min(x0, x1) < 0 else [])
        shifts_y = [0] + ([-n] if max(y0, y1) > n else []) + ([n] if min(y0, y1) < 0 else [])
        for dx in shifts_x:
            for dy in shifts_y:
                cv2.line(img, (int(x0 + dx), int(y0 + dy)), (int(x1 + dx), int(y1 + dy)), col,
                         thick, cv2.LINE_AA)
    return img


def _blur_wrap(tex: np.ndarray, ksize: int) -> np.ndarray:
    """Box blur of a periodic tile (wrap-around borders)."""
    p = ksize
    padded = np.pad(tex, ((p, p), (p, p), (0, 0)), mode="wrap")
    return np.ascontiguousarray(cv2.blur(padded, (ksize, ksize))[p:-p, p:-p])


def _stable_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in keys])

