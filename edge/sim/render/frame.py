"""Rendered frame types (image, instance mask, stem labels) and JPEG encoding."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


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

