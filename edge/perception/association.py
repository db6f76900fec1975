"""LiDAR-camera association: each image stem detection selects its LiDAR points.

Inputs: a window's points, already deskewed point by point into the site frame (ENU metres), the
ground height under each point, the camera's pose in the site frame at the frame's exposure
middle (from the pose track composed with the rig's [camera] mount) and the frame's calibration
(OpenCV pinhole with ``[k1, k2, p1, p2, k3]``).

Steps, all vectorised over points:

1. the column points (``column_low_m``..``column_high_m`` above the ground) are moved into the
   optical frame (x right, y down, z forward) and projected with the intrinsics and distortion
   (``project``, OpenCV's model; pixel (u, v) covers [u, u+1) x [v, v+1), so the OpenCV pixel
   centre (i, j) is at (i + 0.5, j + 0.5) here);
2. per detection, the points that fall inside its mask (dilated by ``mask_dilate_px``) or, for a
   box-only detection, inside its box widened by ``box_margin``;
3. depth clustering and shape checks. ``shape_checks = "finder"`` (default): the LiDAR-only
   finder (``edge.perception.lidar_stems.find_stems``: connected components at breast height,
   arc, verticality and column checks) runs on the selected points alone, so background points
   behind the stem and foreground occluders fall into clusters of their own and foliage fails
   the checks; the found stem whose projected footprint (1-D IoU of the image columns its points
   span against the box's, or the mask's on the same rows) best matches the detection is the
   stem, nearer on a tie; its points are the finder's column around it. ``"light"``: the
   breast-height band points among them are split into connected components (``link_m``); the
   cluster that best matches the detection is the stem, clusters on a stem the LiDAR-only finder
   accepted in the whole window first, then those shaped like a stem's near side (an arc with
   an empty inside and its centre beyond the points), nearer on a tie; its points are the
   selected column points within ``surface_margin_m`` of its circle (Kasa fit);
4. a detection that yields no stem gives no candidate (counted by reason); two detections on
   one stem give one (``camera_duplicate``);
5. ``seg_uncertainty`` = 1 - the IoU of the detection's horizontal extent and the projected
   footprint of those selected points (all heights of the column), measured per detection at
   run time, for the measurement's segmentation term.

Rejections are counted by reason (``camera_*``) in the counter the caller passes.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from edge.kasa import kasa_circle
from edge.perception.detection import Detection
from edge.perception.lidar_stems import LidarStemConfig, StemCandidate, find_stems
from edge.perception.projection import CameraView, project

__all__ = [
    "AssociationConfig",
    "CameraCandidate",
    "CameraView",
    "associate",
    "project",
]


@dataclass(frozen=True)
class AssociationConfig:
    """Heights are metres above the local ground; ``box_margin`` is a fraction of the box width
    added on each side (plus ``margin_px``); depths are metres along the optical axis."""

    column_low_m: float = 0.3
    column_high_m: float = 2.5
    band_low_m: float = 1.0
    band_high_m: float = 1.6
    min_depth_m: float = 0.8
    max_depth_m: float = 25.0
    box_margin: float = 0.15
    margin_px: float = 3.0
    mask_dilate_px: int = 3
    link_m: float = 0.08
    min_points: int = 8
    max_dbh_m: float = 0.9
    min_iou: float = 0.3
    arc_residual_ratio: float = 0.2
    arc_residual_m: float = 0.03
    inside_margin_m: float = 0.06
    max_inside_fraction: float = 0.05
    max_arc_deg: float = 300.0  # one viewpoint sees the near half; range noise widens it
    surface_margin_m: float = 0.15
    shape_checks: Literal["finder", "light"] = "finder"
    view_border_px: float = 8.0  # a LiDAR stem this far inside the image is in the camera's view


@dataclass(frozen=True)
class CameraCandidate:
    """A stem selected through one detection: approximate centre and radius (site ENU m), the
    ground height there (m), the indices of its points in the window, and what measurement
    needs from the image."""

    east_m: float
    north_m: float
    radius_m: float
    ground_z: float
    index: np.ndarray
    seg_uncertainty: float  # 1 - IoU of the detection and the cluster's projected footprint
    detection_score: float
    box_size_px: float  # box height in pixels of the original image
    detection: int  # index of the detection in the frame's list
    lean: tuple[float, float] = (0.0, 0.0)  # the finder's (dx/dz, dy/dz), see StemCandidate


def _iou_1d(a0: float, a1: float, b0: float, b1: float) -> float:
    inter = max(0.0, min(a1, b1) - max(a0, b0))
    union = max(a1, b1) - min(a0, b0)
    return inter / union if union > 0 else 0.0


def _components(xy: np.ndarray, link_m: float) -> np.ndarray:
    """Connected-component labels (N,) of points closer than ``link_m`` in the plane."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(xy).query_pairs(link_m, output_type="ndarray")
    n = len(xy)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), (n, n))
    return connected_components(graph, directed=False)[1]


def _mask_columns(mask: np.ndarray, scale: float, v0: float, v1: float) -> tuple[float, float]:
    """The horizontal extent [x0, x1) in original-image pixels of a mask (given at 1/``scale`` of
    the original resolution) over the original-image rows [v0, v1); empty: (nan, nan)."""
    h = mask.shape[0]
    r0 = int(np.clip(np.floor(v0 / scale), 0, h - 1))
    r1 = int(np.clip(np.ceil(v1 / scale), r0 + 1, h))
    cols = np.flatnonzero(mask[r0:r1].any(axis=0))
    if len(cols) == 0:
        return float("nan"), float("nan")
    return cols[0] * scale, (cols[-1] + 1) * scale


def associate(
    xyz: np.ndarray,
    sensor_xyz: np.ndarray,
    ground_z: np.ndarray,
    view: CameraView,
    detections: list[Detection],
    config: AssociationConfig,
    rejections: Counter[str],
    *,
    mask_scale: float = 1.0,
    lidar_stems: Sequence[StemCandidate] = (),
    stem_config: LidarStemConfig | None = None,
) -> list[CameraCandidate]:
    """Stem candidates of one window through one frame's detections.

    ``xyz`` (N, 3) site ENU points of the window, ``sensor_xyz`` (N, 3) the LiDAR origin at each
    point's firing, ``ground_z`` (N,) the ground height under each (NaN where unknown).
    Detection boxes are in pixels of the original image; masks may be at 1/``mask_scale`` of its
    resolution. Two detections that select the same stem give one candidate (the better IoU),
    counted as ``camera_duplicate``. ``lidar_stems``: the LiDAR-only finder's stems of the same
    window; a cluster on one of them (its centroid within the stem's radius plus 10 cm) ranks
    first, as its shape has already passed the finder's stricter column checks.
    ``stem_config``: the LiDAR-only finder's settings, for ``shape_checks = "finder"``.
    """
    c = config
    if not detections:
        return []
    h = xyz[:, 2] - ground_z
    column = np.flatnonzero((h >= c.column_low_m) & (h <= c.column_high_m))
    if len(column) == 0:
        rejections["camera_no_points"] += len(detections)
        return []
    p_cam = view.to_camera(xyz[column])
    uv, valid = project(p_cam, view.calibration, c.min_depth_m)
    valid &= p_cam[:, 2] <= c.max_depth_m
    column, uv, hc, depth = column[valid], uv[valid], h[column[valid]], p_cam[valid, 2]
    band = (hc >= c.band_low_m) & (hc <= c.band_high_m)
    stems = np.array([[s.east_m, s.north_m, s.radius_m] for s in lidar_stems]).reshape(-1, 3)
    found: list[tuple[float, CameraCandidate]] = []
    for k, det in enumerate(detections):
        x1, y1, x2, y2 = det.box_xyxy
        if det.mask is not None:
            sel = _in_mask(det.mask, uv, mask_scale, c.mask_dilate_px)
        else:
            m = c.box_margin * (x2 - x1) + c.margin_px
            mv = c.box_margin * (x2 - x1) + c.margin_px
            sel = (
                (uv[:, 0] >= x1 - m)
                & (uv[:, 0] <= x2 + m)
                & (uv[:, 1] >= y1 - mv)
                & (uv[:, 1] <= y2 + mv)
            )
        picked = np.flatnonzero(sel & band)
        if len(picked) < c.min_points:
            rejections["camera_too_few_points"] += 1
            continue
        if c.shape_checks == "finder":
            cand = _through_finder(
                xyz, sensor_xyz, ground_z, column, uv, depth, sel, det, k, c,
                stem_config or LidarStemConfig(), rejections, mask_scale,
            )
            if cand is not None:
                found.append((1.0 - cand.seg_uncertainty, cand))
            continue
        idx = column[picked]
        labels = _components(xyz[idx, :2], c.link_m)
        choice: tuple[tuple[bool, bool, float, float], float, np.ndarray, str | None] | None = None
        for lab in np.unique(labels):
            members = picked[labels == lab]
            if len(members) < c.min_points:
                continue
            u0, u1 = float(uv[members, 0].min()), float(uv[members, 0].max())
            iou = _iou_1d(u0, u1, *_reference(det, uv[members], mask_scale))
            d = float(np.median(depth[members]))
            idx_m = column[members]
            shape = _not_a_stem(xyz[idx_m, :2], sensor_xyz[idx_m, :2], c)
            centroid = xyz[idx_m, :2].mean(axis=0)
            known = bool(len(stems)) and bool(np.any(
                np.hypot(stems[:, 0] - centroid[0], stems[:, 1] - centroid[1]) < stems[:, 2] + 0.1
            ))
            if known:
                shape = None
            rank = (known, shape is None, iou, -d)
            if choice is None or rank > choice[0]:
                choice = (rank, iou, members, shape)
        if choice is None:
            rejections["camera_too_few_points"] += 1
            continue
        _, iou, members, shape = choice
        if shape is not None:
            rejections[shape] += 1
            continue
        if iou < c.min_iou:
            rejections["camera_low_iou"] += 1
            continue
        pts = xyz[column[members], :2]
        centroid = pts.mean(axis=0)
        if np.max(np.hypot(*(pts - centroid).T)) > c.max_dbh_m / 2 + 0.05:
            rejections["camera_too_wide"] += 1
            continue
        cx, cy, r, _ = kasa_circle(pts)
        if not np.isfinite(r) or r > c.max_dbh_m / 2 or np.hypot(cx - centroid[0],
                                                                  cy - centroid[1]) > c.max_dbh_m:
            # a flat or noisy arc: keep its centroid and half its spread as the circle
            cx, cy = float(centroid[0]), float(centroid[1])
            r = float(np.max(np.hypot(*(pts - centroid).T)))
        near = sel & (np.hypot(xyz[column, 0] - cx, xyz[column, 1] - cy) <= r + c.surface_margin_m)
        index = np.sort(column[near])
        # the footprint measured: every selected point of the stem's column, not only the band
        iou = _iou_1d(float(uv[near, 0].min()), float(uv[near, 0].max()), *_reference(
            det, uv[near], mask_scale))
        cand = CameraCandidate(
            east_m=float(cx),
            north_m=float(cy),
            radius_m=float(r),
            ground_z=float(np.nanmedian(ground_z[column[members]])),
            index=index,
            seg_uncertainty=float(1.0 - iou),
            detection_score=float(det.score),
            box_size_px=float(y2 - y1),
            detection=k,
        )
        found.append((iou, cand))
    return _unique(found, rejections)


def _through_finder(
    xyz: np.ndarray,
    sensor_xyz: np.ndarray,
    ground_z: np.ndarray,
    column: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    sel: np.ndarray,
    det: Detection,
    k: int,
    c: AssociationConfig,
    stem_config: LidarStemConfig,
    rejections: Counter[str],
    mask_scale: float,
) -> CameraCandidate | None:
    """The LiDAR-only finder run on the points one detection selected (its clustering splits
    them by depth; its shape and column checks keep foliage out): the found stem whose projected
    footprint best matches the detection, nearer on a tie. Finder rejections are counted with a
    ``camera_`` prefix."""
    at = np.flatnonzero(sel)  # positions in the projected column arrays
    subset = column[at]  # indices into the window
    local: Counter[str] = Counter()
    stems = find_stems(xyz[subset], sensor_xyz[subset], ground_z[subset], stem_config, local)
    if not stems:
        reason = max(((n, r) for r, n in local.items() if r != "small_cluster"), default=None)
        rejections["camera_" + (reason[1] if reason else "small_cluster")] += 1
        return None
    best: tuple[float, float, StemCandidate] | None = None
    for stem in stems:
        pos = at[stem.index]
        iou = _iou_1d(float(uv[pos, 0].min()), float(uv[pos, 0].max()),
                      *_reference(det, uv[pos], mask_scale))
        d = float(np.median(depth[pos]))
        if best is None or (iou, -d) > (best[0], -best[1]):
            best = (iou, d, stem)
    assert best is not None
    iou, _, stem = best
    if iou < c.min_iou:
        rejections["camera_low_iou"] += 1
        return None
    return CameraCandidate(
        east_m=stem.east_m,
        north_m=stem.north_m,
        radius_m=stem.radius_m,
        ground_z=stem.ground_z,
        index=np.sort(subset[stem.index]),
        seg_uncertainty=float(1.0 - iou),
        detection_score=float(det.score),
        box_size_px=float(det.height_px),
        detection=k,
        lean=stem.lean,
    )


def _unique(found: list[tuple[float, CameraCandidate]], rejections: Counter[str]
            ) -> list[CameraCandidate]:
    """Candidates whose circles overlap are one stem: the best IoU is kept (ties: the earlier
    detection), the others counted as ``camera_duplicate``; the output keeps detection order."""
    kept: list[CameraCandidate] = []
    for _, cand in sorted(found, key=lambda f: (-f[0], f[1].detection)):
        if any(np.hypot(cand.east_m - o.east_m, cand.north_m - o.north_m)
               < max(cand.radius_m, o.radius_m) + 0.05 for o in kept):
            rejections["camera_duplicate"] += 1
            continue
        kept.append(cand)
    return sorted(kept, key=lambda cand: cand.detection)


def _reference(det: Detection, uv: np.ndarray, mask_scale: float) -> tuple[float, float]:
    """The detection's horizontal extent (original pixels) over the rows the points ``uv``
    cover: the mask's columns there, else the box's."""
    x1, _, x2, _ = det.box_xyxy
    if det.mask is None:
        return x1, x2
    b0, b1 = _mask_columns(det.mask, mask_scale, float(uv[:, 1].min()), float(uv[:, 1].max()))
    return (b0, b1) if np.isfinite(b0) else (x1, x2)


def _not_a_stem(xy: np.ndarray, sensors: np.ndarray, c: AssociationConfig) -> str | None:
    """Why a breast-height cluster (site ENU m) is not the near side of a stem seen from the
    LiDAR, or None: a circle must fit it (residual RMS at most ``arc_residual_ratio`` of the
    radius, or ``arc_residual_m``) with a radius a stem can have, its centre must lie beyond the
    points as seen from the sensor, at most ``max_inside_fraction`` of the points may lie well
    inside the circle (foliage scatters through its volume; a stem has a surface), and the points
    may cover at most ``max_arc_deg`` around the centre (one viewpoint sees the near half)."""
    cx, cy, r, rms = kasa_circle(xy)
    if not (np.isfinite(r) and r <= c.max_dbh_m / 2):
        return "camera_radius_implausible"
    if rms > max(c.arc_residual_ratio * r, c.arc_residual_m):
        return "camera_not_an_arc"
    origin = sensors.mean(axis=0)
    if np.hypot(cx - origin[0], cy - origin[1]) < np.hypot(*(xy.mean(axis=0) - origin)):
        return "camera_concave_arc"
    inside = np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) < r - c.inside_margin_m
    if inside.mean() > c.max_inside_fraction:
        return "camera_inner_circle_not_empty"
    a = np.sort(np.arctan2(xy[:, 1] - cy, xy[:, 0] - cx))
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    if 360.0 - np.degrees(gaps.max()) > c.max_arc_deg:
        return "camera_arc_wraps_around"
    return None


def _in_mask(mask: np.ndarray, uv: np.ndarray, scale: float, dilate_px: int) -> np.ndarray:
    """(N,) bool: projected points inside a boolean mask held at 1/``scale`` resolution,
    dilated by ``dilate_px`` original pixels."""
    m = np.asarray(mask, bool)
    if dilate_px > 0:
        import cv2

        k = max(1, int(np.ceil(dilate_px / scale)))
        m = cv2.dilate(m.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
    col = np.clip((uv[:, 0] / scale).astype(np.int64), 0, m.shape[1] - 1)
    row = np.clip((uv[:, 1] / scale).astype(np.int64), 0, m.shape[0] - 1)
    return m[row, col]
