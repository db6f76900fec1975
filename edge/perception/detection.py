"""The interface between the image stem detector and the LiDAR-camera association.

A detector takes one decoded image and returns stem detections in the pixels of that image;
the association (``edge.perception.association``) selects each detection's LiDAR points. The
ONNX implementation is ``edge.perception.detector.OnnxDetector``; anything with the same
``detect`` method (a user's own runtime, a recorded stream of detections) plugs in unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Detection:
    """One detected stem.

    ``box_xyxy``: (x1, y1, x2, y2) in pixels of the original image, continuous coordinates
    (pixel (u, v) covers [u, u+1) x [v, v+1)), x right, y down.
    ``score``: detector confidence in [0, 1]. ``label``: class name (``"stem"``).
    ``mask``: boolean H x W instance mask over the original image when the model gives one,
    else None.
    """

    box_xyxy: tuple[float, float, float, float]
    score: float
    label: str = "stem"
    mask: np.ndarray | None = None

    @property
    def width_px(self) -> float:
        return self.box_xyxy[2] - self.box_xyxy[0]

    @property
    def height_px(self) -> float:
        return self.box_xyxy[3] - self.box_xyxy[1]


class Detector(Protocol):
    """A stem detector: ``image`` is H x W x 3 uint8 BGR (OpenCV order) of the original size."""

    def detect(self, image: np.ndarray) -> list[Detection]: ...
