"""Render style: the domain-randomisation knobs of one rendered sequence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

