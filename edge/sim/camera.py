"""Synthetic camera for the forest simulator: a z-buffered ray-cast renderer of a ``Scene``.

What it draws (site ENU metres; the camera in the OpenCV optical frame, x right, y down,
z forward):
- sky: a horizon-to-zenith gradient, procedural clouds and a sun glow;
- a distant forest "wall" just outside the scene bounds (hazed trunks and canopy), unlabelled;
- the terrain, textured with leaf litter, moss and grass, lit by the sun through a dappled canopy
  and darkened by baked stem shadows and ambient occlusion at stem bases;
- every stem, ray-cast analytically against its real outline (``Stem.radius``: taper, lobes,
  buttress), bark-textured per species look (grey beech, red-brown pine, dark spruce, white birch),
  shaded by the sun and the ambient light;
- crowns above the crown base, shrubs (undergrowth) and camera-only ground clutter as ellipsoids
  with leafy, partly transparent foliage; fallen logs as bark-textured cylinders;
- then distance haze, exposure (a stateless auto-exposure), white balance, vignetting, defocus
  blur and sensor noise.

The lens model is OpenCV's pinhole with ``[k1, k2, p1, p2, k3]``: each output (distorted) pixel is
rendered along its own undistorted ray, so the image matches ``cv2.projectPoints`` of the scene.
Ground and sky are computed per pixel once at half resolution and upsampled; stems, logs, shrubs
and crowns are ray-cast at full resolution, each only inside its projected screen box.

The instance mask holds, per pixel, the ``tree_id`` of the stem that is the nearest surface there
(0 elsewhere), and the labels are the bounding boxes of those pixels, so labels agree with the
rendered pixels by construction. Everything is deterministic in (scene, calibration, style, seed,
pose, frame_index).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from drivers.messages import CameraCalibration

__all__ = [
    "CameraRenderer",
    "RenderStyle",
    "RenderedFrame",
    "StemLabel",
    "encode_jpeg",
    "undistorted_rays",
]

_NEAR_M = 0.05            # near clipping distance of the ray casts (m)
_MAX_RANGE_M = 250.0      # objects beyond this range (or beyond the haze) are not drawn (m)
_WALL_MIN_M = 45.0        # the distant-forest wall is at least this far (horizontal, m)
_WALL_MARGIN_M = 12.0     # and this far beyond the scene bounds (m)
_BARK_TILE = (512, 128)   # bark texture tile (rows along the height, columns around the stem)
_BARK_TILE_M = (2.0, 0.5)  # the tile's size on the stem (height, arc length) at scale 1 (m)
_GROUND_TILE = 2048       # ground texture tile side (px)
_GROUND_TILE_M = 12.0     # its side on the ground (m)
_SPECIES = ("beech", "pine", "spruce", "birch")
_GEOMETRY_STEP = 8        # sky, wall and terrain hits are cast every 8th pixel (smooth)
_STEM_ITERATIONS = 2      # fixed-point steps on the outline radius after the bounding cylinder


# --------------------------------------------------------------------------------------------
# Style: the domain-randomisation knobs
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RenderStyle:
    """Appearance knobs of one rendered sequence (domain randomisation); all have defaults.

    Angles in degrees; the sun azimuth is ENU, counter-clockwise from +east. Colours are linear
    factors on an sRGB-like [0, 1] scale. ``RenderStyle.random(rng)`` draws a plausible one.
    """

    species_mix: tuple[float, float, float, float] = (0.3, 0.3, 0.3, 0.1)  # beech pine spruce birch
    bark_hue_shift_deg: float = 0.0       # hue rotation of all bark colours
    bark_saturation: float = 1.0          # saturation factor of bark colours
    bark_brightness: float = 1.0          # brightness factor of bark colours
    bark_contrast: float = 1.0            # contrast of the bark texture around its mean
    bark_texture_scale: float = 1.0       # size factor of bark features (furrows, plates)
    sun_elevation_deg: float = 35.0
    sun_azimuth_deg: float = 210.0
    sun_strength: float = 0.75            # direct light on a surface facing the sun
    ambient: float = 0.55                 # sky light
    canopy_gaps: float = 0.45             # fraction of the sun that reaches the floor (dapple)
    cloud_cover: float = 0.4              # 0 clear .. 1 overcast
    exposure: float = 1.0                 # exposure bias on top of the auto-exposure
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # r, g, b gains
    haze: float = 0.012                   # extinction coefficient (1/m)
    haze_rgb: tuple[float, float, float] = (0.52, 0.57, 0.58)
    blur_px: float = 0.6                  # Gaussian defocus sigma (pixels)
    noise_sigma: float = 2.0              # sensor noise (8-bit digital numbers)
    clutter: float = 0.5                  # camera-only ferns/bushes density and wall density
    crown_density: float = 0.75           # foliage coverage of crowns (0 = no crowns drawn)
    foliage_hue_shift_deg: float = 0.0    # green .. yellow-green
    ground_mix: tuple[float, float, float] = (0.5, 0.3, 0.2)  # litter, moss, grass
    vignette: float = 0.25                # brightness loss at the image corners

    @classmethod
    def random(cls, rng: np.random.Generator) -> RenderStyle:
        """Draw a random style (uniform over plausible ranges) from ``rng``."""
        mix = rng.dirichlet((1.2, 1.2, 1.2, 0.5))
        ground = rng.dirichlet((2.5, 1.2, 0.6))
        sun_el = float(rng.uniform(12.0, 65.0))
        overcast = float(rng.uniform(0.0, 1.0))
        wb = rng.normal(1.0, 0.04, 3).clip(0.9, 1.1)
        grey = float(rng.uniform(0.42, 0.68))         # blue-grey to green-grey air light
        haze_rgb = grey * np.array([rng.uniform(0.9, 1.0), rng.uniform(0.97, 1.06),
                                    rng.uniform(1.0, 1.1)])
        return cls(
            species_mix=tuple(float(x) for x in mix),
            bark_hue_shift_deg=float(rng.uniform(-8.0, 8.0)),
            bark_saturation=float(rng.uniform(0.7, 1.15)),
            bark_brightness=float(rng.uniform(0.75, 1.25)),
            bark_contrast=float(rng.uniform(0.7, 1.4)),
            bark_texture_scale=float(rng.uniform(0.6, 1.6)),
            sun_elevation_deg=sun_el,
            sun_azimuth_deg=float(rng.uniform(0.0, 360.0)),
            sun_strength=float(rng.uniform(0.3, 0.95) * (1.0 - 0.7 * overcast)),
            ambient=float(rng.uniform(0.4, 0.7)),
            canopy_gaps=float(rng.uniform(0.2, 0.8)),
            cloud_cover=overcast,
            exposure=float(rng.uniform(0.75, 1.3)),
            white_balance=tuple(float(x) for x in wb),
            haze=float(rng.uniform(0.004, 0.04)),
            haze_rgb=tuple(float(x) for x in haze_rgb),
            blur_px=float(rng.uniform(0.0, 1.6)),
            noise_sigma=float(rng.uniform(0.5, 5.0)),
            clutter=float(rng.uniform(0.0, 1.0)),
            crown_density=float(rng.uniform(0.4, 0.9)),
            foliage_hue_shift_deg=float(rng.uniform(-15.0, 25.0)),
            ground_mix=tuple(float(x) for x in ground),
            vignette=float(rng.uniform(0.0, 0.45)),
        )


# --------------------------------------------------------------------------------------------
# Output types
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StemLabel:
    """One visible stem in one frame.

    ``box_xyxy``: pixel-edge bounding box of its visible instance pixels in the full image
    (x1, y1 inclusive edges, x2, y2 exclusive: a single pixel (u, v) is (u, v, u+1, v+1)).
    ``visible_px``: number of its visible pixels. ``distance_m``: range from the camera centre to
    the stem axis at 1.3 m above its base (m).
    """

    tree_id: int
    box_xyxy: tuple[float, float, float, float]
    visible_px: int
    distance_m: float


@dataclass
class RenderedFrame:
    """One rendered image with its ground truth.

    ``rgb``: (H, W, 3) uint8. ``instance``: (H, W) int32, the ``tree_id`` of the stem that is the
    nearest surface at each pixel, 0 elsewhere. ``labels``: one per visible stem.
    """

    rgb: np.ndarray
    instance: np.ndarray
    labels: list[StemLabel] = field(default_factory=list)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """Encode an (H, W, 3) uint8 RGB image as baseline JPEG bytes."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"encode_jpeg needs an (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


# --------------------------------------------------------------------------------------------
# Lens: undistorted rays per distorted pixel, and the forward projection
# --------------------------------------------------------------------------------------------
def _distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion of normalised coordinates (x, y) -> distorted normalised (x', y')."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistorted_rays(calib: CameraCalibration, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit rays (..., 3) in the optical frame through distorted pixel coordinates (u, v).

    Inverts OpenCV's model by fixed-point iteration followed by Newton steps on the exact
    forward model (so a ray re-projects onto its pixel to well under 0.01 px where the model is
    invertible).
    """
    dist = np.asarray(calib.dist, dtype=np.float64)
    xd = (np.asarray(u, np.float64) - calib.cx) / calib.fx
    yd = (np.asarray(v, np.float64) - calib.cy) / calib.fy
    x, y = xd.copy(), yd.copy()
    if np.any(dist != 0.0):
        k1, k2, p1, p2, k3 = dist
        for _ in range(12):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        eps = 1e-6
        for _ in range(3):  # Newton with a numerical Jacobian of the forward model
            fx0, fy0 = _distort(x, y, dist)
            fxx, fyx = _distort(x + eps, y, dist)
            fxy, fyy = _distort(x, y + eps, dist)
            a, b = (fxx - fx0) / eps, (fxy - fx0) / eps
            c, d = (fyx - fy0) / eps, (fyy - fy0) / eps
            ex, ey = xd - fx0, yd - fy0
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            x = x + (d * ex - b * ey) / det
            y = y + (a * ey - c * ex) / det
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# Procedural textures (periodic, made once per renderer)
# --------------------------------------------------------------------------------------------
def _fft_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_rows: float,
               sigma_cols: float) -> np.ndarray:
    """Periodic Gaussian-filtered white noise, zero mean and unit standard deviation.

    ``sigma_rows``/``sigma_cols``: correlation lengths in pixels along rows (y) and columns (x).
    """
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    gain = np.exp(-2.0 * (math.pi ** 2) * ((fy * sigma_rows) ** 2 + (fx * sigma_cols) ** 2))
    out = np.fft.irfft2(np.fft.rfft2(white) * gain, s=shape)
    out -= out.mean()
    return (out / (out.std() + 1e-12)).astype(np.float32)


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
    # litter: overlapping leaves ~4-6 cm in several browns over dark humus
    tex = np.empty((n, n, 3), np.float32)
    tex[:] = _rgb(0.22, 0.18, 0.13)
    palette = [(0.42, 0.32, 0.22), (0.33, 0.25, 0.17), (0.50, 0.40, 0.27), (0.38, 0.34, 0.28),
               (0.28, 0.21, 0.15)]
    for col in palette:
        blob = _fft_noise(rng, shape, 3.5, 3.5)
        mask = (blob > 1.0)[..., None]
        shade = 1.0 + 0.12 * fine[..., None]
        tex = np.where(mask, _rgb(*col) * np.float32(rng.uniform(0.9, 1.1)) * shade, tex)
    tex *= (1.0 + 0.10 * fine)[..., None]
    moss_n = _fft_noise(rng, shape, 1.5, 1.5)
    moss = _rgb(0.24, 0.33, 0.12) * (1.0 + 0.35 * moss_n[..., None])
    blade = _fft_noise(rng, shape, 2.2, 0.9) + 0.7 * _fft_noise(rng, shape, 0.9, 2.0)
    grass = _rgb(0.36, 0.41, 0.20) * (1.0 + 0.25 * blade[..., None])
    grass = np.where((blade > 1.2)[..., None], grass * _rgb(1.2, 1.15, 0.95), grass)
    q_moss = np.quantile(patch, 1.0 - w_moss) if w_moss > 0.01 else np.inf
    q_grass = np.quantile(patch2, 1.0 - w_grass) if w_grass > 0.01 else np.inf
    a_moss = np.clip((patch - q_moss) * 4.0 + 0.5 + 0.3 * moss_n, 0.0, 1.0)[..., None]
    a_grass = np.clip((patch2 - q_grass) * 4.0 + 0.5 + 0.3 * blade, 0.0, 1.0)[..., None]
    tex = tex * (1.0 - a_moss) + moss * a_moss
    tex = tex * (1.0 - a_grass) + grass * a_grass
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


def _mip(tex: np.ndarray, levels: int) -> list[np.ndarray]:
    """Box-blurred copies of a periodic tile (same size), for minified lookups."""
    out = [tex]
    for k in range(1, levels):
        out.append(_blur_wrap(tex, 2 ** k + 1))
    return out


def _blur_wrap(tex: np.ndarray, ksize: int) -> np.ndarray:
    """Box blur of a periodic tile (wrap-around borders)."""
    p = ksize
    padded = np.pad(tex, ((p, p), (p, p), (0, 0)), mode="wrap")
    return np.ascontiguousarray(cv2.blur(padded, (ksize, ksize))[p:-p, p:-p])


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


@functools.lru_cache(maxsize=4)
def _texture_set(seed: int, style: RenderStyle) -> dict[str, Any]:
    """All procedural textures of one (seed, style), made once and shared read-only."""
    rng = _stable_rng(seed, 0x7E47)
    st = style
    out: dict[str, Any] = {"bark": [_bark_texture(rng, sp, st) for sp in _SPECIES]}
    ground = _mip(_ground_texture(rng, st), 4)
    out["ground"] = ground
    albedo = ground[-1].reshape(-1, 3).mean(axis=0).astype(np.float32) / 255.0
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


def _stable_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in keys])


# --------------------------------------------------------------------------------------------
# Per-object records (precomputed once per renderer)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _StemLook:
    species: int                 # index into _SPECIES
    tint: np.ndarray             # (3,) colour factor for this tree
    n_wrap: int                  # bark tiles around the circumference
    axis_dir: np.ndarray         # (3,) unit axis direction (site ENU)
    base: np.ndarray             # (3,) axis point at the base (site ENU)
    cos_lean: float
    r_bound: float               # upper bound of the outline radius over the whole stem (m)
    top_h: float                 # height above base where the drawn stem ends (m)
    moss_side: float             # azimuth of the mossy side (rad, ENU)


_ROUND, _CONE, _FLAT = 0, 1, 2     # foliage sprite shapes
_SPRITE = 256                      # sprite template side (px)
_N_VARIANTS = 3                    # templates per shape


@dataclass
class _Buffer:
    """Colour (H, W, 3) float, depth (H, W) m and optional stem instance ids (H, W)."""

    colour: np.ndarray
    depth: np.ndarray
    instance: np.ndarray | None = None

    def write(self, x0: int, y0: int, x1: int, pix: np.ndarray, t: np.ndarray,
              col: np.ndarray, tree_id: int) -> None:
        """Write winning pixels ``pix`` (flat indices inside the box) of one surface."""
        w = x1 - x0
        rows = y0 + pix // w
        cols = x0 + pix % w
        self.depth[rows, cols] = t
        self.colour[rows, cols] = col
        if self.instance is not None:
            self.instance[rows, cols] = tree_id


class _RadiusTable:
    """``Stem.radius`` tabulated on a polar-angle x height grid (512 angles; heights every
    2 cm up to 2 m, every 25 cm above), looked up nearest in angle and linear in height."""

    _N_THETA = 512
    _FINE_H, _FINE_TOP, _COARSE_H = 0.02, 2.0, 0.25

    def __init__(self, stem: Any, top_h: float) -> None:
        fine = np.arange(0.0, self._FINE_TOP, self._FINE_H)
        coarse = np.arange(self._FINE_TOP, max(top_h, self._FINE_TOP) + self._COARSE_H,
                           self._COARSE_H)
        self._n_fine = fine.size
        h = np.concatenate([fine, coarse])
        theta = (np.arange(self._N_THETA) + 0.5) / self._N_THETA * 2 * math.pi - math.pi
        tab = np.asarray(stem.radius(theta[None, :], h[:, None]), np.float32)
        tab[h > top_h] = 0.0
        self._flat = np.ascontiguousarray(tab).reshape(-1)
        self._rows = h.size

    def lookup(self, theta: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Radius (m) at polar angles theta (rad, ENU) and heights h (m above the base)."""
        h = np.clip(h, 0.0, None)
        f = np.where(h < self._FINE_TOP, h / self._FINE_H,
                     self._n_fine + (h - self._FINE_TOP) / self._COARSE_H)
        f = np.clip(f, 0.0, self._rows - 1.001).astype(np.float32)
        i0 = f.astype(np.int64)
        w = f - i0
        it = ((theta + math.pi) * (self._N_THETA / (2 * math.pi))).astype(np.int64)
        it = np.clip(it, 0, self._N_THETA - 1)
        k = i0 * self._N_THETA + it
        return self._flat[k] * (1.0 - w) + self._flat[k + self._N_THETA] * w


@functools.lru_cache(maxsize=4)
def _ray_grids(calib: CameraCalibration) -> tuple[Any, ...]:
    """Per-pixel rays of one calibration (shared read-only): full, half and quarter resolution
    (H, W, 3) optical-frame unit rays, the largest valid normalised radius of the lens model,
    the largest angle of any ray from the optical axis (rad), and a 16 px tile grid (tile side,
    (T, 3) tile axes, (T,) tile half-angles, grid shape) for conservative screen boxes."""
    rays = _grid_rays(calib, 1)
    half = _grid_rays(calib, 2)
    quarter = _grid_rays(calib, _GEOMETRY_STEP)
    r = np.hypot(rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2])
    r_valid = float(r.max()) * 1.02
    fov_max = float(np.arccos(np.clip(rays[..., 2].min(), -1.0, 1.0))) + 1e-3
    t = 16
    hh, ww = (calib.height // t) * t, (calib.width // t) * t
    blocks = rays[:hh, :ww].reshape(hh // t, t, ww // t, t, 3)
    axis = blocks.mean(axis=(1, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    dots = np.sum(blocks * axis[:, None, :, None, :], axis=-1)
    half_ang = np.arccos(np.clip(dots.min(axis=(1, 3)), -1.0, 1.0)) + 2e-3
    for arr in (rays, half, quarter):
        arr.flags.writeable = False
    return rays, half, quarter, r_valid, fov_max, (t, axis.reshape(-1, 3), half_ang.reshape(-1),
                                                   axis.shape[:2])


def _grid_rays(calib: CameraCalibration, step: int) -> np.ndarray:
    """Optical-frame unit rays at the centres of ``step`` x ``step`` pixel blocks."""
    nw, nh = -(-calib.width // step), -(-calib.height // step)
    off = 0.5 * (step - 1)
    u, v = np.meshgrid(step * np.arange(nw) + off, step * np.arange(nh) + off)
    return undistorted_rays(calib, u, v).astype(np.float32)


class CameraRenderer:
    """Renders a ``Scene`` through an OpenCV camera; see the module docstring.

    ``scene`` follows ``edge.sim.scene`` (terrain, stems, shrubs, logs, bounds); ``calib`` gives
    the image size, intrinsics and distortion; ``style`` the appearance; ``seed`` the texture and
    noise draws (same seed, same pixels).
    """

    def __init__(self, scene: Any, calib: CameraCalibration, *, style: RenderStyle | None = None,
                 seed: int = 0) -> None:
        if calib.width < 8 or calib.height < 8 or calib.fx <= 0 or calib.fy <= 0:
            raise ValueError(f"invalid camera calibration {calib}")
        self.scene = scene
        self.calib = calib
        self.style = style if style is not None else RenderStyle()
        self.seed = int(seed)
        self._w, self._h = int(calib.width), int(calib.height)
        self._dist = np.asarray(calib.dist, np.float64)
        rng = _stable_rng(self.seed, 0xCA3E7A)
        self._init_rays()
        self._init_textures()
        self._init_stems()
        self._init_foliage(rng)
        self._init_lightmap()
        self._init_post(rng)

    # ---------------------------------------------------------------- initialisation
    def _init_rays(self) -> None:
        (self._rays_cam, self._rays_half, self._rays_quarter, self._r_valid, self._fov_max,
         self._tiles) = _ray_grids(self.calib)

    def _init_textures(self) -> None:
        st = self.style
        tex = _texture_set(self.seed, st)
        self._bark = tex["bark"]
        self._bark_mips: dict[tuple[int, int], np.ndarray] = {}
        self._ground = tex["ground"]
        self._floor_far = tex["floor_far"]
        self._clouds = tex["clouds"]
        self._macro = tex["macro"]
        self._dapple_lit = tex["dapple_lit"]
        self._wall_trunks = tex["wall_trunks"]
        self._wall_top = tex["wall_top"]
        self._wall_base = tex["wall_base"]
        self._wall_noise = tex["wall_noise"]
        self._templates = tex["templates"]
        self._shaded_cache: dict[tuple[int, ...], list[np.ndarray]] = {}
        sun_el = math.radians(st.sun_elevation_deg)
        sun_az = math.radians(st.sun_azimuth_deg)
        self._sun = np.array([math.cos(sun_el) * math.cos(sun_az),
                              math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)], np.float32)
        self._haze_rgb = np.asarray(st.haze_rgb, np.float32)
        self._haze_low = self._haze_rgb * _rgb(0.55, 0.62, 0.52)
        self._max_range = float(min(_MAX_RANGE_M, 6.0 / max(st.haze, 1e-4)))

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
        ee = e0 + res * np.arange(math.ceil((e1 - e0) / res) + 1)
        nn = n0 + res * np.arange(math.ceil((n1 - n0) / res) + 1)
        eg, ng = np.meshgrid(ee, nn)
        ter = self.scene.terrain
        hgt = np.asarray(ter.height(eg, ng), np.float64)
        nrm = np.asarray(ter.normal(eg, ng), np.float64)
        raster = np.stack([hgt, -nrm[..., 0] / nrm[..., 2], -nrm[..., 1] / nrm[..., 2]], axis=-1)
        self._ter_raster = np.ascontiguousarray(raster.astype(np.float32))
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

    def _init_post(self, rng: np.random.Generator) -> None:
        h, w = self._h, self._w
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        rr = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        vig = (1.0 - self.style.vignette * np.clip(rr / 2.0, 0.0, 1.0) ** 1.2).astype(np.float32)
        wb = np.asarray(self.style.white_balance, np.float32)
        self._gain = np.ascontiguousarray(vig[..., None] * wb[None, None, :] * 255.0)
        pad = 64
        self._noise_pad = pad
        self._noise = (rng.standard_normal((h + pad, w + pad, 3)).astype(np.float32)
                       * np.float32(self.style.noise_sigma))

    # ---------------------------------------------------------------- rendering
    def render(self, R_site_cam: np.ndarray, t_site_cam: np.ndarray,
               frame_index: int) -> RenderedFrame:
        """Render one frame.

        ``R_site_cam`` (3, 3) maps optical-frame vectors (x right, y down, z forward) to site
        ENU; ``t_site_cam`` (3,) is the camera centre in site ENU metres; ``frame_index`` seeds
        the per-frame sensor noise and exposure flicker.
        """
        R = np.asarray(R_site_cam, np.float64).reshape(3, 3)
        o = np.asarray(t_site_cam, np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(o))):
            raise ValueError("camera pose must be finite")
        h, w = self._h, self._w
        clock = [time.process_time()]
        timings: dict[str, float] = {}

        def lap(name: str) -> None:
            clock.append(time.process_time())
            timings[name] = (clock[-1] - clock[-2]) * 1e3

        rot = R.astype(np.float32)                         # d_site = _xf(d_cam, rot)
        half = self._background(rot, o)
        lap("background")
        self._draw_foliage(half, rot, o, R)
        lap("foliage")
        colour = cv2.resize(half.colour, (w, h), interpolation=cv2.INTER_LINEAR)
        depth = cv2.resize(half.depth, (w, h), interpolation=cv2.INTER_NEAREST)
        full = _Buffer(colour, depth, np.zeros((h, w), np.int32))
        self._draw_logs(full, rot, o, R)
        lap("upsample+logs")
        stem_boxes = self._draw_stems(full, rot, o, R)
        lap("stems")
        rgb = self._post(full.colour, frame_index)
        lap("post")
        labels = self._labels(full.instance, stem_boxes, o)
        lap("labels")
        self.last_timings_ms = timings
        return RenderedFrame(rgb=rgb, instance=full.instance, labels=labels)

    # ---------------------------------------------------------------- screen boxes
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
        pc = (centres - o) @ R                                   # (M, K, 3) camera frame
        r = radii[..., None]
        offs = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1], [0, -1.42], [0, 1.42], [-1.42, 0],
                         [1.42, 0]], np.float64)
        pts = np.empty((*pc.shape[:2], len(offs), 3))
        pts[..., 0] = pc[..., None, 0] + r * offs[:, 0]
        pts[..., 1] = pc[..., None, 1] + r * offs[:, 1]
        pts[..., 2] = (pc[..., 2] - radii)[..., None]
        u, v, ok = self._project(pts)
        dist = np.linalg.norm(pc, axis=-1)
        ang_r = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0.0, 1.0))
        out_of_view = (dist > radii) & (
            np.arccos(np.clip(pc[..., 2] / np.maximum(dist, 1e-9), -1.0, 1.0))
            - ang_r > self._fov_max)
        behind = ((pc[..., 2] + radii < _NEAR_M) | out_of_view)[..., None]
        unsure = ~ok & ~behind
        big = 1e9
        x0 = np.floor(np.where(ok, u, big).min(axis=(1, 2))) - 2
        y0 = np.floor(np.where(ok, v, big).min(axis=(1, 2))) - 2
        x1 = np.ceil(np.where(ok, u, -big).max(axis=(1, 2))) + 3
        y1 = np.ceil(np.where(ok, v, -big).max(axis=(1, 2))) + 3
        boxes = np.stack([x0, y0, x1, y1], axis=1)
        for m in np.flatnonzero(unsure.any(axis=(1, 2))):
            boxes[m] = self._tile_box(centres[m], radii[m], R, o)
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, self._w)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, self._h)
        return boxes.astype(np.int64)

    def _tile_box(self, centres: np.ndarray, radii: np.ndarray, R: np.ndarray,
                  o: np.ndarray) -> np.ndarray:
        """Screen box of a sphere chain from the real per-pixel rays on a 16 px tile grid (where a
        sphere crosses the image plane or leaves the region where the lens model is valid)."""
        t, axis, half, grid = self._tiles
        v = (centres - o) @ R                                     # camera frame (K, 3)
        dist = np.linalg.norm(v, axis=1)
        if np.any(dist <= radii):
            return np.array([0, 0, self._w, self._h], np.float64)
        ang = np.arccos(np.clip(axis @ (v / dist[:, None]).T, -1.0, 1.0))   # (T, K)
        lim = half[:, None] + np.arcsin(np.clip(radii / dist, 0.0, 1.0))[None, :]
        hit = np.any(ang < lim, axis=1).reshape(grid)
        if not hit.any():
            return np.array([0, 0, 0, 0], np.float64)
        rows = np.flatnonzero(hit.any(axis=1))
        cols = np.flatnonzero(hit.any(axis=0))
        x1 = self._w if cols[-1] == grid[1] - 1 else (cols[-1] + 1) * t
        y1 = self._h if rows[-1] == grid[0] - 1 else (rows[-1] + 1) * t
        return np.array([cols[0] * t, rows[0] * t, x1, y1], np.float64)

    # ---------------------------------------------------------------- background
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
        stack = np.zeros((n, 14), np.float32)
        stack[:, 0:3] = self._sky(dq) * q[:, None]
        stack[:, 3] = q
        stack[wi, 4:7] = wall_col
        stack[wi, 9] = hz
        nw = self._wall_trunks.size
        ia = ((np.arctan2(dq[wi, 1], dq[wi, 0]) / (2 * math.pi) + 0.5) * nw).astype(np.int64)
        stack[wi, 13] = self._wall_top[ia % nw]
        stack[:, 4:7] *= cand[:, None]
        stack[:, 9] *= cand
        stack[:, 13] *= cand
        stack[:, 7] = cand
        stack[:, 8] = t_w * q
        gi = np.flatnonzero(use_g)
        if gi.size:
            p = o.astype(np.float32) + t_g[gi, None] * dq[gi]
            stack[gi, 10] = t_g[gi]
            stack[gi, 11] = 1.0
            stack[gi, 12] = self._ground_light(p, dq[gi], t_g[gi])
        up = cv2.resize(stack.reshape(hq, wq, 14), (wh, hh),
                        interpolation=cv2.INTER_LINEAR).reshape(-1, 14)
        colour = np.empty((hh * wh, 3), np.float32)
        depth = np.full(hh * wh, 1e4, np.float32)
        k = np.flatnonzero(up[:, 11] <= 0.5)                         # sky or wall
        colour[k] = up[k, 0:3] / np.maximum(up[k, 3:4], 1e-6)
        kw = k[up[k, 7] > 0.05]                                      # wall candidates
        cw = up[kw, 7]
        wall = up[kw, 9] < up[kw, 13]                                # hz < treeline (x cw)
        kw, cw = kw[wall], cw[wall]
        colour[kw] = up[kw, 4:7] / cw[:, None]
        depth[kw] = up[kw, 8] / np.maximum(up[kw, 3], 1e-6)
        colour = colour.reshape(hh, wh, 3)
        depth = depth.reshape(hh, wh)
        self._ground_half(up, rot, o, colour, depth)
        return _Buffer(colour, depth)

    def _ground_half(self, up: np.ndarray, rot: np.ndarray, o: np.ndarray, colour: np.ndarray,
                     depth: np.ndarray) -> None:
        """Textured ground into the half-resolution colour and depth (in place), from the
        upsampled quarter-resolution range and light (normalised by the ground weight)."""
        idx = np.flatnonzero(up[:, 11] > 0.5)
        if idx.size == 0:
            return
        wg = up[idx, 11]
        tg = up[idx, 10] / wg
        light = up[idx, 12] / wg
        dh = _xf(self._rays_half.reshape(-1, 3)[idx], rot)
        p = o.astype(np.float32) + tg[:, None] * dh
        c = self._ground_albedo(p, tg, dh)
        c *= light[:, None]
        colour.reshape(-1, 3)[idx] = self._haze(c, tg, 0.0)
        depth.reshape(-1)[idx] = tg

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
            hz = self._terrain(o[0] + tf * dd[:, 0], o[1] + tf * dd[:, 1])[0]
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
        hz0 = self._terrain(np.array([o[0]]), np.array([o[1]]))[0][0]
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
            hz = self._terrain(o[0] + ts * dd[k, 0], o[1] + ts * dd[k, 1])[0]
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
            g = o[2] + m * dd[k, 2] - self._terrain(o[0] + m * dd[k, 0], o[1] + m * dd[k, 1])[0]
            a = np.where(g > 0, m, a)
            b = np.where(g > 0, b, m)
        t_out[idx[k]] = 0.5 * (a + b)
        hit[idx[k]] = True

    def _ground_albedo(self, p: np.ndarray, t: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Forest-floor texture colour (N, 3) at points p (N, 3) seen along rays d at range t,
        from the mip level that matches the pixel footprint."""
        scale = _GROUND_TILE / _GROUND_TILE_M
        mx = np.mod(p[:, 0] * scale, _GROUND_TILE).astype(np.float32)
        my = np.mod(p[:, 1] * scale, _GROUND_TILE).astype(np.float32)
        cos_in = np.clip(-d[:, 2], 0.1, 1.0)
        footprint = t * 2.0 / self.calib.fx * scale / np.sqrt(cos_in)     # texels per pixel
        level = np.rint(np.clip(np.log2(np.maximum(footprint, 1e-3)), 0,
                                len(self._ground) - 1)).astype(np.int64)
        col = np.empty((p.shape[0], 3), np.float32)
        for k, tex in enumerate(self._ground):
            sel = np.flatnonzero(level == k)
            if sel.size:
                col[sel] = _sample(tex, mx[sel], my[sel], cv2.BORDER_WRAP)
        return col * np.float32(1.0 / 255.0)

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
        sun = self._sun
        lift = np.clip(18.0 - (p[:, 2] - self._z_ref), 0.0, None) / max(float(sun[2]), 0.1)
        du = ((p[:, 0] + sun[0] * lift) * 10.0).astype(np.int64) % 512
        dv = ((p[:, 1] + sun[1] * lift) * 10.0).astype(np.int64) % 512
        return self._dapple_lit[dv, du]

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
            facing = np.clip(-(nn * d).sum(axis=1), 0.0, 1.0)
            amb = st.ambient * (0.5 + 0.5 * facing)
        return (amb + st.sun_strength * lam * lit).astype(np.float32)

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
        zg = self._terrain(o[0] + tw * dd[:, 0], o[1] + tw * dd[:, 1])[0]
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

    # ---------------------------------------------------------------- stems
    def _draw_stems(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray,
                    R: np.ndarray) -> dict[int, tuple[int, int, int, int]]:
        stems = self.scene.stems
        if not stems:
            return {}
        looks = self._looks
        bases = self._stem_bases
        rng_2d = np.hypot(bases[:, 0] - o[0], bases[:, 1] - o[1])
        keep = np.flatnonzero(rng_2d < self._max_range)
        if keep.size == 0:
            return {}
        k_samples = 24
        frac = np.linspace(0.0, 1.0, k_samples)
        tops = np.array([looks[i].top_h for i in keep])
        axes = np.stack([looks[i].axis_dir for i in keep])
        coss = np.array([looks[i].cos_lean for i in keep])
        rb = np.array([looks[i].r_bound for i in keep])
        s = (tops / coss)[:, None] * frac[None, :]                       # axial coordinate
        centres = bases[keep][:, None, :] + s[..., None] * axes[:, None, :]
        spacing = tops / coss / (k_samples - 1)
        radii = np.sqrt(rb ** 2 + (0.5 * spacing) ** 2)[:, None] * np.ones((1, k_samples))
        boxes = self._boxes(centres, radii, R, o)
        drawn: dict[int, tuple[int, int, int, int]] = {}
        for j in np.argsort(rng_2d[keep]):
            x0, y0, x1, y1 = (int(v) for v in boxes[j])
            if x1 <= x0 or y1 <= y0:
                continue
            i = int(keep[j])
            if self._cast_stem(fb, rot, o, stems[i], looks[i], (x0, y0, x1, y1)):
                drawn[int(stems[i].tree_id)] = (x0, y0, x1, y1)
        return drawn

    def _cast_stem(self, fb: _Buffer, rot: np.ndarray, o: np.ndarray, stem: Any,
                   look: _StemLook, box: tuple[int, int, int, int]) -> bool:
        """Ray-cast one stem inside its screen box; returns whether any pixel won.

        The ray meets the bounding cylinder first; then, twice, the cylinder of the outline
        radius at the current hit's polar angle and height is intersected again (a fixed-point
        iteration on ``Stem.radius``).
        """
        x0, y0, x1, y1 = box
        d = _xf(self._rays_cam[y0:y1, x0:x1].reshape(-1, 3), rot)     # unit rays, site ENU
        u = look.axis_dir
        w = o - look.base
        wu = float(w @ u)
        wp = w - wu * u                                   # camera offset across the axis
        # with unit rays: |d_perp|^2 = 1 - (d.u)^2 and d_perp.wp = d.wp (wp is across u)
        proj = _xf(d, np.stack([u, wp]))
        du, b = proj[:, 0], proj[:, 1]
        a = 1.0 - du * du
        c0 = float(wp @ wp)
        disc = b * b - a * (c0 - look.r_bound ** 2)
        cand = np.flatnonzero((disc > 0) & (a > 1e-6))
        if cand.size == 0:
            return False
        a, b, du, disc = a[cand], b[cand], du[cand], disc[cand]
        # perpendicular ray components in x, y (what the polar angle needs)
        px = d[cand, 0] - du * np.float32(u[0])
        py = d[cand, 1] - du * np.float32(u[1])
        wpx, wpy = np.float32(wp[0]), np.float32(wp[1])
        top = look.top_h
        table = self._radius_table(stem, look)
        for _ in range(_STEM_ITERATIONS):
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            hgt = (wu + t * du) * look.cos_lean
            rad = table.lookup(np.arctan2(wpy + t * py, wpx + t * px), hgt)
            disc = b * b - a * (c0 - rad * rad)
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        hgt = (wu + t * du) * look.cos_lean
        hit = np.flatnonzero((disc >= 0) & (t > _NEAR_M) & (hgt > -1.0) & (hgt <= top))
        if hit.size == 0:
            return False
        pix, t_hit = cand[hit], t[hit]
        win = t_hit < fb.depth[y0:y1, x0:x1].reshape(-1)[pix]
        if not np.any(win):
            return False
        sel = hit[win]
        pix, t_hit, hgt = pix[win], t_hit[win], hgt[sel]
        dd = d[pix]
        q = wp.astype(np.float32) + t_hit[:, None] * (dd - du[sel, None] * u.astype(np.float32))
        theta = np.arctan2(q[:, 1], q[:, 0])
        nrm = q / (np.linalg.norm(q, axis=1, keepdims=True) + 1e-9)
        col = self._bark_colour(look, theta, hgt, t_hit, stem)
        p = o.astype(np.float32) + t_hit[:, None] * dd
        col *= self._light(p, nrm, dd, ground=False)[:, None]
        fb.write(x0, y0, x1, pix, t_hit, self._haze(col, t_hit, hgt), int(stem.tree_id))
        return True

    def _radius_table(self, stem: Any, look: _StemLook) -> _RadiusTable:
        return self._radius_tables[int(stem.tree_id)]

    def _bark_colour(self, look: _StemLook, theta: np.ndarray, hgt: np.ndarray, t: np.ndarray,
                     stem: Any) -> np.ndarray:
        th, tw = _BARK_TILE
        sc = self.style.bark_texture_scale
        cu = ((theta / (2 * math.pi) + 0.5) * look.n_wrap * tw).astype(np.int64) % tw
        cv = (np.maximum(hgt, 0.0) / (_BARK_TILE_M[0] * sc) * th).astype(np.int64) % th
        texel_m = _BARK_TILE_M[0] * sc / th
        footprint = float(np.median(t)) / self.calib.fx / texel_m
        level = int(np.clip(np.rint(np.log2(max(footprint, 1e-3)) * 0.8), 0, 2))
        col = self._bark_mip(look.species, level)[cv * tw + cu] * look.tint
        sp = _SPECIES[look.species]
        if sp == "pine":                 # thin, orange-red flaky bark on the upper stem
            k = np.flatnonzero(hgt > 0.45 * float(stem.height_m))
            if k.size:
                a = np.clip((hgt[k] - 0.45 * float(stem.height_m)) / 3.0, 0.0, 1.0)[:, None]
                c = col[k]
                col[k] = c * (1.0 - a) + a * _rgb(0.70, 0.42, 0.26) * (0.75 + 0.5 * c / c.mean())
        low = np.flatnonzero(hgt < 1.4)  # moss on one side, soil-darkened base
        if low.size:
            hl = hgt[low]
            moss = np.clip(np.cos(theta[low] - look.moss_side) - 0.2, 0.0, None)
            moss = (moss * np.clip(1.0 - hl / 1.4, 0.0, 1.0) * 0.7)[:, None]
            dark = 1.0 - np.clip(1.0 - hl / 0.25, 0.0, 1.0)[:, None] * 0.4
            if sp == "birch":
                dark = dark * (1.0 - 0.7 * np.clip(1.0 - hl / 0.9, 0.0, 1.0)[:, None])
            col[low] = (col[low] * (1.0 - moss) + moss * _rgb(0.25, 0.35, 0.12)) * dark
        return col.astype(np.float32, copy=False)

    def _bark_mip(self, species: int, level: int) -> np.ndarray:
        key = (species, level)
        if key not in self._bark_mips:
            tex = self._bark[species]
            if level > 0:
                tex = _blur_wrap(tex, 2 ** level + 1)
            self._bark_mips[key] = np.ascontiguousarray(tex).reshape(-1, 3)
        return self._bark_mips[key]

    def _haze_colour(self, z_rel: np.ndarray | float) -> np.ndarray:
        """Colour of the air light at height z_rel (m) above the ground: darker and greener
        near the floor (light scattered in the shaded understorey), brighter above 8 m."""
        w = np.clip(np.asarray(z_rel, np.float32) / 8.0, 0.0, 1.0)[..., None]
        return self._haze_low * (1.0 - w) + self._haze_rgb * w

    def _haze(self, col: np.ndarray, t: np.ndarray, z_rel: np.ndarray | float) -> np.ndarray:
        """Distance haze on colours (N, 3) at ranges t (N,) m and heights z_rel above ground."""
        f = np.exp(-self.style.haze * t)[:, None]
        return col * f + self._haze_colour(z_rel) * (1.0 - f)

    # ---------------------------------------------------------------- foliage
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
            shaded = [self._shade_template(tpl, sun_q) for tpl in self._templates]
            if len(self._shaded_cache) > 64:
                self._shaded_cache.clear()
            self._shaded_cache[key] = shaded
        hh, wh = fb.depth.shape
        fog = np.exp(-st.haze * dist[idx])
        air = self._haze_colour(self._fol_c[idx, 2] - self._z_ref) * (1.0 - fog[:, None])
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
            spr = spr[sy0:sy0 + cy1 - cy0, sx0:sx0 + cx1 - cx0]
            t = dist[i] - rh[i] * spr[..., 4]
            dsub = fb.depth[cy0:cy1, cx0:cx1]
            win = (spr[..., 3] > 0.0) & (t < dsub)
            if not win.any():
                continue
            col = spr[..., :3][win] * (self._fol_col[i] * fog[j])
            col += air[j]
            fb.colour[cy0:cy1, cx0:cx1][win] = col
            dsub[win] = t[win]

    def _shade_template(self, tpl: np.ndarray, sun_cam: np.ndarray) -> np.ndarray:
        """Per-frame lit sprite (S, S, 5): rgb light factor, coverage, depth offset."""
        st = self.style
        nrm = tpl[..., 2:5]
        lam = np.clip(_xf(nrm, sun_cam[None, :])[..., 0], 0.0, None)
        top = np.clip(-nrm[..., 1] * 0.5 + 0.5, 0.0, 1.0)            # y down: -y is up
        light = (st.ambient * (0.45 + 0.45 * top) + st.sun_strength * lam * (0.4 + 0.6 * top))
        light = light * tpl[..., 5]
        out = np.empty((*tpl.shape[:2], 5), np.float32)
        out[..., 0:3] = light[..., None]
        out[..., 3] = tpl[..., 0]
        out[..., 4] = tpl[..., 1]
        return out

    # ---------------------------------------------------------------- logs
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

    # ---------------------------------------------------------------- post-processing, labels
    def _post(self, colour: np.ndarray, frame_index: int) -> np.ndarray:
        """Stateless auto-exposure, exposure bias, white balance, vignette, blur and noise."""
        st = self.style
        frng = _stable_rng(self.seed, int(frame_index), 0xF0)
        lum = float(colour[::8, ::8].mean())
        auto = float(np.clip(0.42 / max(lum, 1e-3), 0.6, 2.2)) ** 0.7
        gain = st.exposure * auto * float(np.exp(frng.normal(0.0, 0.02)))
        img = colour
        if st.blur_px > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), st.blur_px)
        img = cv2.multiply(img, self._gain, scale=gain)
        pad = self._noise_pad
        oy, ox = (int(v) for v in frng.integers(0, pad, 2))
        img = cv2.add(img, self._noise[oy:oy + self._h, ox:ox + self._w])
        return cv2.convertScaleAbs(img)      # saturating cast; |x| only touches noise below 0

    def _labels(self, instance: np.ndarray, boxes: dict[int, tuple[int, int, int, int]],
                o: np.ndarray) -> list[StemLabel]:
        labels: list[StemLabel] = []
        by_id = {int(s.tree_id): s for s in self.scene.stems}
        for tid, (x0, y0, x1, y1) in sorted(boxes.items()):
            sub = instance[y0:y1, x0:x1] == tid
            n = int(np.count_nonzero(sub))
            if n == 0:
                continue
            rows = np.flatnonzero(sub.any(axis=1))
            cols = np.flatnonzero(sub.any(axis=0))
            bh = np.asarray(by_id[tid].axis_at(np.array([1.3])), np.float64).reshape(3)
            labels.append(StemLabel(
                tree_id=tid,
                box_xyxy=(float(x0 + cols[0]), float(y0 + rows[0]), float(x0 + cols[-1] + 1),
                          float(y0 + rows[-1] + 1)),
                visible_px=n,
                distance_m=float(np.linalg.norm(bh - o)),
            ))
        return labels


def _xf(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Row vectors a (..., 3) times m.T, i.e. (..., k) with out[..., i] = m[i] . a, as float32
    via ``cv2.transform`` (SIMD, single pass; numpy's BLAS path is slow for 3-wide rows)."""
    shape = a.shape[:-1]
    src = np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 1, 3)
    mat = np.asarray(m, np.float32).reshape(-1, 3)
    out = cv2.transform(src, mat)
    return out.reshape(*shape, mat.shape[0])


def _sample(src: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of an image at float pixel coordinates (N,) -> (N, C) (cv2.remap)."""
    n = x.size
    if n == 0:
        return np.zeros((0, src.shape[2] if src.ndim == 3 else 1), src.dtype)
    cols = 1024
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(src, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=border)
    return out.reshape(rows * cols, -1)[:n]


def benchmark(n_frames: int = 20, *, seed: int = 0) -> dict[str, float]:
    """Median CPU milliseconds per 1280x800 frame (render stages and JPEG encoding) along a
    drive down lane 0 of ``make_scene(seed)`` with a random style. Prints nothing; see main."""
    from edge.sim.scene import make_scene

    scene = make_scene(seed)
    calib = CameraCalibration(1280, 800, 800.0, 800.0, 640.0, 400.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    t0 = time.process_time()
    renderer = CameraRenderer(scene, calib, style=RenderStyle.random(np.random.default_rng(seed)),
                              seed=seed)
    init_ms = (time.process_time() - t0) * 1e3
    e0, e1, _, _ = scene.bounds
    lane = float(scene.lanes_north_m[0])
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # looking east
    stages: dict[str, list[float]] = {}
    for i in range(n_frames):
        e = e0 + 2.0 + (e1 - e0 - 4.0) * i / max(n_frames - 1, 1)
        z = float(np.asarray(scene.terrain.height(np.array([e]), np.array([lane]))).reshape(-1)[0])
        t = time.process_time()
        frame = renderer.render(R, np.array([e, lane, z + 0.9]), i)
        render_ms = (time.process_time() - t) * 1e3
        t = time.process_time()
        encode_jpeg(frame.rgb)
        stages.setdefault("jpeg", []).append((time.process_time() - t) * 1e3)
        stages.setdefault("render", []).append(render_ms)
        for k, v in renderer.last_timings_ms.items():
            stages.setdefault(k, []).append(v)
    out = {f"{k}_ms": float(np.median(v)) for k, v in stages.items()}
    out["frame_total_ms"] = out["render_ms"] + out["jpeg_ms"]
    out["init_ms"] = init_ms
    return out


if __name__ == "__main__":
    cv2.setNumThreads(1)
    for name, value in benchmark().items():
        print(f"{name:>22s} {value:8.1f}")
