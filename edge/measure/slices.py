"""The breast-height band and the neighbouring slices of a stem (heights above local ground)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

__all__ = ["Band", "breast_height_band", "neighbour_slices"]


@dataclass(frozen=True)
class Band:
    """Points of one height interval: mask over the candidate points, heights in m above ground."""

    mask: np.ndarray  # (N,) bool
    low_m: float
    high_m: float

    @property
    def n(self) -> int:
        return int(self.mask.sum())

    @property
    def centre_m(self) -> float:
        return 0.5 * (self.low_m + self.high_m)


def breast_height_band(
    height_m: np.ndarray,
    *,
    breast_height_m: float = 1.3,
    half_width_m: float = 0.10,
    max_half_width_m: float = 0.30,
    min_points: int = 8,
    step_m: float = 0.05,
) -> Band:
    """The band breast_height +/- half_width (m above ground), widened in step_m steps up to
    max_half_width until it holds min_points (a VLP-16 puts only a few rings on a stem). The
    returned band may still hold fewer points; the caller gates on its size."""
    hw = half_width_m
    while True:
        mask = np.abs(height_m - breast_height_m) <= hw
        if mask.sum() >= min_points or hw >= max_half_width_m - 1e-9:
            return Band(mask, breast_height_m - hw, breast_height_m + hw)
        hw = min(hw + step_m, max_half_width_m)


def neighbour_slices(
    height_m: np.ndarray,
    *,
    low_m: float = 1.0,
    high_m: float = 1.6,
    slice_height_m: float = 0.2,
) -> list[Band]:
    """Consecutive slices of slice_height between low and high (m above ground), e.g. 1.0-1.2,
    1.2-1.4, 1.4-1.6: the consistency check of the breast-height section."""
    edges = np.arange(low_m, high_m + 1e-9, slice_height_m)
    return [
        Band((height_m >= lo) & (height_m < hi), float(lo), float(hi))
        for lo, hi in itertools.pairwise(edges)
    ]
