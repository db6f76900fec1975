"""Per-frame stem detection labels beside a simulated recording, in formats trainers read.

Layout under ``out_dir`` (the recording's directory):
- ``labels/<t_ns>.txt``: YOLO segmentation labels (ultralytics "YOLO-seg"), one line per stem:
  ``0 x1 y1 x2 y2 ...`` (class 0 = stem), the outline polygon of its visible instance mask in
  coordinates normalised by the image width and height (0..1, origin at the top-left corner);
  an empty file for a frame without visible stems (a background image);
- ``labels/coco.json``: the same frames as one COCO instance-segmentation data set (written by
  ``close()``): ``images`` (``file_name`` ``images/<t_ns>.jpg``, ``width``, ``height``, ``t_ns``),
  ``annotations`` (``bbox`` [x, y, w, h] pixels of the visible mask's bounding box,
  ``segmentation`` polygons in pixels, ``area`` = visible pixels, ``tree_id``, ``distance_m``)
  and one category ``stem``;
- ``images/<t_ns>.jpg`` when ``save_images=True`` (so ``images/`` and ``labels/`` pair up as
  YOLO expects).

``t_ns`` is the frame's sensor stamp, int64 nanoseconds since the Unix epoch (UTC). Pixel
coordinates are continuous: pixel (u, v) covers [u, u+1) x [v, v+1).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.sim.camera import RenderedFrame, StemLabel, encode_jpeg

__all__ = ["LabelError", "LabelWriter", "mask_polygons"]

STEM_CLASS = 0
STEM_CATEGORY = "stem"


class LabelError(ValueError):
    """A frame or stamp that cannot be labelled (bad stamp, duplicate stamp, closed writer)."""


def mask_polygons(mask: np.ndarray, offset: tuple[int, int] = (0, 0),
                  epsilon_px: float = 0.5) -> list[np.ndarray]:
    """Outline polygons (K, 2) of the connected parts of a boolean mask, in pixel coordinates of
    the full image (``offset`` = (x, y) of the mask's top-left pixel), largest part first.

    Contours run within 1/4 px of the outer edges of the boundary pixels, simplified to within
    ``epsilon_px``; a part too small for a polygon becomes its pixel-edge box.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    # trace on a 2x upsampled mask so the contour runs within 1/4 px of the pixel edges
    k = 2
    up = cv2.resize(m, (m.shape[1] * k, m.shape[0] * k), interpolation=cv2.INTER_NEAREST)
    up = cv2.copyMakeBorder(up, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    contours, _ = cv2.findContours(up, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    shift = np.asarray(offset, np.float64) + (-1.0 + 0.5) / k
    approx = [cv2.approxPolyDP(c, k * epsilon_px, True) for c in contours]
    sizes = [a.shape[0] for a in approx]
    # back to the original mask's pixel edges, in full-image coordinates (exact: the values
    # are multiples of 1/4), all contours in one pass
    allp = np.concatenate(approx).reshape(-1, 2) * (1.0 / k) + shift
    # areas by the shoelace formula, all contours at once (exact on multiples of 1/4 px)
    n_pts = np.asarray(sizes)
    starts = np.cumsum(n_pts) - n_pts
    nxt = np.arange(1, allp.shape[0] + 1)
    nxt[starts + n_pts - 1] = starts
    x, y = allp[:, 0], allp[:, 1]
    areas = np.abs(np.add.reduceat(x * y[nxt] - x[nxt] * y, starts)) * 0.5
    polys: list[tuple[float, int, np.ndarray]] = []
    for i, (n, a0, area) in enumerate(zip(sizes, starts.tolist(), areas.tolist(), strict=True)):
        pts = allp[a0:a0 + n]
        if n < 3:
            (x0, y0), (x1, y1) = (pts[0].tolist(), pts[-1].tolist())
            x0, x1, y0, y1 = min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1)
            pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            area = (x1 - x0) * (y1 - y0)
        polys.append((-area, i, pts))
    polys.sort(key=lambda p: (p[0], p[1]))
    return [p for _, _, p in polys]


def _merge_polygons(polys: list[np.ndarray]) -> np.ndarray:
    """One polygon from several (YOLO-seg holds one per object): each further part is joined
    to the largest part by a zero-width bridge between their nearest vertices (all parts in
    one distance computation; parts bridged at the same vertex follow one another)."""
    main = polys[0]
    if len(polys) == 1:
        return main
    parts = polys[1:]
    sizes = np.array([p.shape[0] for p in parts])
    allp = np.concatenate(parts)
    # squared distances (M, N) as |a|^2 + |b|^2 - 2 a.b: exact, as the vertices are
    # multiples of 1/4 px well inside float64's integer range
    d = main @ (-2.0 * allp.T)
    d += (main[:, 0] * main[:, 0] + main[:, 1] * main[:, 1])[:, None]
    d += (allp[:, 0] * allp[:, 0] + allp[:, 1] * allp[:, 1])[None, :]
    col_min = d.min(axis=0)
    col_arg = d.argmin(axis=0)
    starts = np.cumsum(sizes) - sizes
    owner = np.repeat(np.arange(sizes.size), sizes)
    best = np.lexsort((col_min, owner))[starts]               # nearest vertex of each part
    best_j = best.tolist()
    at = col_arg[best].tolist()                               # main vertex of each bridge
    segs, prev = [], 0
    for k in sorted(range(len(parts)), key=lambda k: (at[k], k)):
        i, part, j = at[k], parts[k], best_j[k] - int(starts[k])
        segs.append(main[prev:i + 1])
        segs.append(part[j:])
        segs.append(part[: j + 1])
        prev = i
    segs.append(main[prev:])
    return np.concatenate(segs)


class LabelWriter:
    """Writes the labels of rendered frames beside a recording (see the module docstring).

    ``min_visible_px``: stems with fewer visible pixels are left out of the files (too small
    for a detector to learn from). Use as a context manager or call ``close()``.
    """

    def __init__(self, out_dir: str | os.PathLike[str], *, yolo: bool = True,
                 coco: bool = True, save_images: bool = False, jpeg_quality: int = 90,
                 min_visible_px: int = 16) -> None:
        self.out_dir = Path(out_dir)
        self.labels_dir = self.out_dir / "labels"
        self.images_dir = self.out_dir / "images"
        self.labels_dir.mkdir(parents=True, exist_ok=True)
        if save_images:
            self.images_dir.mkdir(parents=True, exist_ok=True)
        self.yolo, self.coco, self.save_images = yolo, coco, save_images
        self.jpeg_quality = int(jpeg_quality)
        self.min_visible_px = int(min_visible_px)
        self._images: list[dict[str, Any]] = []
        self._annotations: list[dict[str, Any]] = []
        self._stamps: set[int] = set()
        self._closed = False
        self._coord_tables: dict[int, np.ndarray] = {}
        self.n_frames = 0
        self.n_labels = 0

    def __enter__(self) -> LabelWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add(self, t_ns: int, frame: RenderedFrame, jpeg: bytes | None = None) -> None:
        """Label one frame stamped ``t_ns`` (int ns since the Unix epoch, UTC). ``jpeg``: the
        frame's encoded image, written under ``images/`` when ``save_images`` (encoded here
        when not given)."""
        if self._closed:
            raise LabelError("LabelWriter is closed")
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer) or int(t_ns) < 0:
            raise LabelError(f"t_ns must be a non-negative integer (ns since the epoch): {t_ns!r}")
        t_ns = int(t_ns)
        if t_ns in self._stamps:
            raise LabelError(f"frame {t_ns} was already labelled")
        self._stamps.add(t_ns)
        h, w = frame.instance.shape
        kept = [lb for lb in frame.labels if lb.visible_px >= self.min_visible_px]
        lines = []
        image_id = len(self._images) + 1
        for lb in kept:
            polys = self._polygons(frame.instance, lb)
            if not polys:
                continue
            merged = _merge_polygons(polys)
            lines.append(f"{STEM_CLASS} " + self._yolo_coords(merged, w, h))
            x0, y0, x1, y1 = lb.box_xyxy
            self._annotations.append({
                "id": len(self._annotations) + 1,
                "image_id": image_id,
                "category_id": 1,
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "area": int(lb.visible_px),
                # vertices are multiples of 1/4 px: exact at 2 decimals already
                "segmentation": [p.reshape(-1).tolist() for p in polys],
                "iscrowd": 0,
                "tree_id": int(lb.tree_id),
                "distance_m": round(float(lb.distance_m), 3),
            })
        if self.yolo:
            _atomic_write(self.labels_dir / f"{t_ns}.txt", "".join(ln + "\n" for ln in lines))
        self._images.append({"id": image_id, "file_name": f"images/{t_ns}.jpg", "width": w,
                             "height": h, "t_ns": t_ns})
        if self.save_images:
            data = jpeg if jpeg is not None else encode_jpeg(frame.rgb, self.jpeg_quality)
            (self.images_dir / f"{t_ns}.jpg").write_bytes(data)
        self.n_frames += 1
        self.n_labels += len(lines)

    def _yolo_coords(self, pts: np.ndarray, w: int, h: int) -> str:
        """"x1 y1 x2 y2 ..." of polygon ``pts`` (K, 2) px, normalised by the image size and
        clipped to 0..1, each as "%.6f". The vertices are multiples of 1/4 px, so the strings
        come from per-size tables of every quarter-pixel position (the same text as formatting
        each value, several times cheaper); any other value is formatted directly."""
        q = np.rint(pts * 4.0)
        if not np.array_equal(q * 0.25, pts):
            norm = np.clip(pts / np.array([w, h], np.float64), 0.0, 1.0)
            flat = norm.reshape(-1).tolist()
            return ("%.6f " * len(flat) % tuple(flat))[:-1]
        tx, ty = self._coord_table(w), self._coord_table(h)
        out = np.empty(2 * pts.shape[0], object)
        out[0::2] = tx[np.clip(q[:, 0], 0, 4 * w).astype(np.int64)]
        out[1::2] = ty[np.clip(q[:, 1], 0, 4 * h).astype(np.int64)]
        return " ".join(out.tolist())

    def _coord_table(self, size: int) -> np.ndarray:
        """"%.6f" of k / 4 / size for k = 0 .. 4 size (object array, cached per size)."""
        tab = self._coord_tables.get(size)
        if tab is None:
            vals = np.clip((np.arange(4 * size + 1) * 0.25) / np.float64(size), 0.0, 1.0)
            tab = np.array([f"{v:.6f}" for v in vals.tolist()], object)
            self._coord_tables[size] = tab
        return tab

    @staticmethod
    def _polygons(instance: np.ndarray, lb: StemLabel) -> list[np.ndarray]:
        x0, y0, x1, y1 = (round(v) for v in lb.box_xyxy)
        sub = instance[y0:y1, x0:x1] == lb.tree_id
        return mask_polygons(sub, (x0, y0)) if sub.any() else []

    def close(self) -> None:
        """Write ``labels/coco.json`` (when COCO output is on); idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.coco:
            doc = {
                "info": {"description": "edge simulator stem labels", "version": "1"},
                "images": self._images,
                "annotations": self._annotations,
                "categories": [{"id": 1, "name": STEM_CATEGORY, "supercategory": "tree"}],
            }
            _atomic_write(self.labels_dir / "coco.json", json.dumps(doc))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
