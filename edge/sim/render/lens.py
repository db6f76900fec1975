"""Lens model: undistorted rays per distorted pixel, per-calibration ray grids, and small
vector helpers (cv2-based transforms, row gathers, bilinear samples)."""

from __future__ import annotations

import functools
from typing import Any

import cv2
import numpy as np

from drivers.messages import CameraCalibration
from edge.sim.render.common import _GEOMETRY_STEP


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

