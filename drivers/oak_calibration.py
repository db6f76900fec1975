"""An OAK camera's own calibration, converted to the OpenCV pinhole model of the image delivered.

The OAK's EEPROM stores, per camera socket, the 3x3 intrinsic matrix at the resolution it was
calibrated at (``getDefaultIntrinsics``: e.g. 1920x1080 or 4056x3040 for the IMX378 RGB camera)
and 14 distortion coefficients in OpenCV's order
``[k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty]`` (rational radial model, thin prism,
tilt). The recording carries CONTRACT's ``[k1, k2, p1, p2, k3]`` for the output size in use, so
two conversions happen here, in numpy (OpenCV only to invert a full model); neither needs a device.

Intrinsics (``scale_intrinsics``): depthai's own rule, that of ``getCameraIntrinsics(socket, W, H)``
with ``keepAspectRatio=True`` (checked against it over random sizes in the tests). The calibrated
``Wc`` x ``Hc`` image is scaled uniformly by ``s`` and centred on the output, the overhang cropped
(or, where negative, the image extended) equally on both sides::

    fx' = s fx    fy' = s fy    cx' = s cx - (s Wc - W) / 2    cy' = s cy - (s Hc - H) / 2

with ``s = max(W / Wc, H / Hc)`` (scale to cover, then crop: ``ImgResizeMode.CROP``), except for a
16:10 or 16:9 calibration (``1.5 < Wc / Hc <= 1.778``) and a 4:3 or narrower output
(``W / H <= 1.34``), where depthai takes ``s = W / Wc``: it treats the wide calibration as a
vertical crop of a 4:3 sensor whose full height the 4:3 output shows. (depthai 3.12 computes this
in float32 and, where ``s Hc`` rounds above ``H``, skips the x crop, leaving ``cx`` off by
``(s Wc - W) / 2``; the rule here always applies it.) As in depthai, pixel
coordinates scale without the half-pixel shift (the difference from ``(c + 0.5) s - 0.5`` is
``0.5 |1 - s|`` px). This rule knows nothing of sensor modes; a v3 device attaches to every frame
the ``ImgTransformation`` it really applied, and ``calibration_from_transformation`` reads that.

Distortion (``reduce_distortion``): distortion acts on normalised coordinates, so it does not
change with scale or crop. When ``k4..k6``, ``s1..s4``, ``tx, ty`` are all zero, ``[k1, k2, p1,
p2, k3]`` are kept exactly. Otherwise simply dropping the higher terms is badly wrong (OAK
calibrations use the rational model with large, mutually cancelling numerator and denominator
terms, e.g. k1 ~ 9, k4 ~ 9: truncation moves corner pixels by hundreds of pixels), so the five
coefficients are refitted so that they reproduce the full 14-term model over a 41 x 26 pixel grid
covering the output image: the 5-term model is linear in its coefficients, so this is a linear
least-squares fit, reweighted (Lawson) towards the smallest largest error. That error, in output
pixels, is returned, and the reduction is logged as a warning naming the dropped terms and it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.messages import CameraCalibration

log = logging.getLogger(__name__)

OAK_DISTORTION_NAMES = (
    "k1",
    "k2",
    "p1",
    "p2",
    "k3",
    "k4",
    "k5",
    "k6",
    "s1",
    "s2",
    "s3",
    "s4",
    "tx",
    "ty",
)
"""The order of the OAK's (and OpenCV's) distortion coefficients."""

GRID_COLUMNS = 41
GRID_ROWS = 26
"""Pixel grid (columns x rows, corners included) over the output image used for the refit."""
LAWSON_ROUNDS = 10
"""Reweighting rounds of the refit (module docstring)."""


class OakCalibrationError(ValueError):
    """A device calibration that cannot be expressed as CONTRACT's OpenCV pinhole model."""


@dataclass(frozen=True, slots=True)
class DistortionReduction:
    """``dist``: OpenCV ``[k1, k2, p1, p2, k3]``; ``exact``: True when the source model had no
    higher-order terms; ``max_error_px``: the largest distance (output pixels) between the
    5-term and the full model over the output image; ``dropped``: the non-zero higher terms;
    ``coverage``: the fraction of the image grid where the full model could be inverted (and so
    where the fit and its error apply)."""

    dist: tuple[float, float, float, float, float]
    exact: bool
    max_error_px: float
    dropped: dict[str, float]
    coverage: float = 1.0


def scale_intrinsics(
    matrix: Sequence[Sequence[float]],
    calibrated_size: tuple[int, int],
    output_size: tuple[int, int],
) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` in pixels of the ``output_size`` image (width, height) made from an
    image of ``calibrated_size`` by depthai's rule: a uniform scale, then centred (module
    docstring)."""
    (wc, hc), (w, h) = calibrated_size, output_size
    if min(wc, hc, w, h) <= 0:
        raise OakCalibrationError(
            f"image sizes must be positive: calibrated {wc}x{hc}, output {w}x{h}"
        )
    k = np.asarray(matrix, dtype=np.float64)
    # depthai sees a wide calibration as a crop of a 4:3 sensor when the output is 4:3 (docstring).
    wide_to_4_3 = 1.5 < wc / hc <= 1.778 and w / h <= 1.34
    s = w / wc if wide_to_4_3 else max(w / wc, h / hc)
    return (
        float(k[0, 0] * s),
        float(k[1, 1] * s),
        float(k[0, 2] * s - (s * wc - w) / 2.0),
        float(k[1, 2] * s - (s * hc - h) / 2.0),
    )


def _pixel_grid(width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(
        np.linspace(0.0, width - 1.0, GRID_COLUMNS), np.linspace(0.0, height - 1.0, GRID_ROWS)
    )
    return np.column_stack([u.ravel(), v.ravel()])


def reduce_distortion(
    coefficients: Sequence[float],
    intrinsics: tuple[float, float, float, float],
    size: tuple[int, int],
) -> DistortionReduction:
    """Reduce up to 14 OpenCV/OAK distortion coefficients to ``[k1, k2, p1, p2, k3]``.

    ``intrinsics`` is ``(fx, fy, cx, cy)`` and ``size`` ``(width, height)`` of the output image,
    in pixels: the refit is weighted and reported in those pixels. Raises OakCalibrationError
    for more than 14 coefficients or non-finite ones, or when the full model cannot be inverted
    over the image (no grid point round-trips)."""
    c = np.zeros(14)
    values = np.asarray(list(coefficients), dtype=np.float64)
    if values.size > 14 or not np.all(np.isfinite(values)):
        raise OakCalibrationError(
            f"expected up to 14 finite distortion coefficients, got {values.tolist()}"
        )
    c[: values.size] = values
    head = (float(c[0]), float(c[1]), float(c[2]), float(c[3]), float(c[4]))
    dropped = {n: float(v) for n, v in zip(OAK_DISTORTION_NAMES[5:], c[5:], strict=True) if v}
    if not dropped:
        return DistortionReduction(head, True, 0.0, {})

    try:
        import cv2  # opencv-python-headless: needed only to invert the full 14-term model
    except ImportError as exc:
        raise OakCalibrationError(
            f"distortion terms {dropped} need refitting, which needs opencv-python-headless"
        ) from exc
    fx, fy, cx, cy = intrinsics
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    pixels = _pixel_grid(*size)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ideal = cv2.undistortPoints(pixels.reshape(-1, 1, 2), k, c, criteria=criteria).reshape(-1, 2)
    back, _ = cv2.projectPoints(
        np.column_stack([ideal, np.ones(len(ideal))]), np.zeros(3), np.zeros(3), k, c
    )
    ok = np.hypot(*(back.reshape(-1, 2) - pixels).T) < 1e-3
    if not ok.any():
        raise OakCalibrationError(
            f"the distortion model {c.tolist()} cannot be inverted over a {size[0]}x{size[1]} image"
        )
    x, y = ideal[ok].T
    xd, yd = (pixels[ok, 0] - cx) / fx, (pixels[ok, 1] - cy) / fy
    r2 = x * x + y * y
    # The 5-term model is linear in (k1, k2, p1, p2, k3): x_d - x = x (k1 r2 + k2 r4 + k3 r6)
    # + 2 p1 x y + p2 (r2 + 2 x2), and likewise for y. Rows are weighted to pixels.
    a = np.empty((2 * x.size, 5))
    a[0::2] = fx * np.column_stack([x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3])
    a[1::2] = fy * np.column_stack([y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3])
    b = np.empty(2 * x.size)
    b[0::2], b[1::2] = fx * (xd - x), fy * (yd - y)
    # Lawson's iteratively reweighted least squares: the weights drift to where the error is
    # largest, so the fit approaches the minimax one (max error ~1/3 of plain least squares').
    weights = np.ones(x.size)
    for _ in range(LAWSON_ROUNDS):
        root = np.repeat(np.sqrt(weights), 2)
        solution, *_ = np.linalg.lstsq(a * root[:, None], b * root, rcond=None)
        error = np.hypot(*(a @ solution - b).reshape(-1, 2).T)
        weights = weights * error + 1e-15
        weights /= weights.sum()
    max_error = float(error.max())
    d = tuple(float(v) for v in solution)
    coverage = float(ok.mean())
    return DistortionReduction((d[0], d[1], d[2], d[3], d[4]), False, max_error, dropped, coverage)


def calibration_from_intrinsics(
    matrix: Sequence[Sequence[float]],
    calibrated_size: tuple[int, int],
    output_size: tuple[int, int],
    coefficients: Sequence[float] = (),
    *,
    frame_id: str = "camera_optical",
    label: str = "camera",
) -> CameraCalibration:
    """The CameraCalibration of the ``output_size`` (width, height) image, from a 3x3 matrix at
    ``calibrated_size`` and up to 14 OpenCV distortion coefficients (module docstring for the
    rules); logs a warning naming ``label`` when higher-order terms had to be refitted."""
    k = np.asarray(matrix, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise OakCalibrationError(
            f"{label}: intrinsic matrix must be 3x3 with positive focal lengths, got {k.tolist()}"
        )
    width, height = int(output_size[0]), int(output_size[1])
    intrinsics = scale_intrinsics(
        k, (int(calibrated_size[0]), int(calibrated_size[1])), (width, height)
    )
    reduction = reduce_distortion(coefficients, intrinsics, (width, height))
    if not reduction.exact:
        log.warning(
            "%s: distortion has higher-order terms %s that CONTRACT's [k1, k2, p1, p2, k3] cannot "
            "hold; refitted the five over %.0f %% of the %dx%d image, max error %.2f px",
            label,
            ", ".join(f"{n}={v:.6g}" for n, v in reduction.dropped.items()),
            100.0 * reduction.coverage,
            width,
            height,
            reduction.max_error_px,
        )
    fx, fy, cx, cy = intrinsics
    return CameraCalibration(width, height, fx, fy, cx, cy, reduction.dist, frame_id)


def _require_perspective(model: Any, label: str) -> None:
    if getattr(model, "name", str(model)) != "Perspective":
        raise OakCalibrationError(
            f"{label}: distortion model {model} is not the OpenCV pinhole (Perspective) model "
            "that CONTRACT's [k1, k2, p1, p2, k3] describes; recalibrate the camera as Perspective"
        )


def calibration_from_handler(
    handler: Any, socket: Any, width: int, height: int, *, frame_id: str = "camera_optical"
) -> CameraCalibration:
    """CameraCalibration of the ``width`` x ``height`` output of ``socket`` (a
    ``depthai.CameraBoardSocket``) from a ``depthai.CalibrationHandler`` (read off a device or
    built from an EEPROM JSON dump): intrinsics by depthai's CROP rule, distortion reduced to
    ``[k1, k2, p1, p2, k3]`` (module docstring). Raises OakCalibrationError when the socket has
    no calibration or its model is not Perspective."""
    label = f"OAK {getattr(socket, 'name', socket)}"
    try:
        matrix, wc, hc = handler.getDefaultIntrinsics(socket)
        model = handler.getDistortionModel(socket)
        coefficients = handler.getDistortionCoefficients(socket)
    except RuntimeError as exc:
        raise OakCalibrationError(f"{label}: no calibration on the device: {exc}") from exc
    _require_perspective(model, label)
    return calibration_from_intrinsics(
        matrix, (wc, hc), (width, height), coefficients, frame_id=frame_id, label=label
    )


def calibration_from_transformation(
    transformation: Any, *, frame_id: str = "camera_optical"
) -> CameraCalibration | None:
    """CameraCalibration from a frame's ``depthai.ImgTransformation`` (depthai v3 attaches one to
    every frame: the calibration carried through the crops and scales the device really applied),
    or None when it carries no intrinsics (zero size). Its matrix is already at the output size."""
    width, height = transformation.getSize()
    if width <= 0 or height <= 0:
        return None
    _require_perspective(transformation.getDistortionModel(), "OAK frame")
    return calibration_from_intrinsics(
        transformation.getIntrinsicMatrix(),
        (width, height),
        (width, height),
        transformation.getDistortionCoefficients(),
        frame_id=frame_id,
        label="OAK frame",
    )
