"""Detection labels beside a recording: YOLO-seg txt and COCO JSON parse back and match the
rendered frames' instance masks and labels."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from drivers.messages import CameraCalibration
from edge.sim.camera import CameraRenderer, RenderedFrame, RenderStyle
from edge.sim.labels import LabelError, LabelWriter, mask_polygons
from edge.sim.scene import make_scene

CALIB = CameraCalibration(640, 400, 400.0, 400.0, 320.0, 200.0, (-0.1, 0.02, 0.0, 0.0, 0.0))
T0 = 1_765_000_000_000_000_000


def look_pose(eye: np.ndarray, yaw_deg: float) -> np.ndarray:
    yaw = math.radians(yaw_deg)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    return np.stack([-left, -np.cross(fwd, left), fwd], axis=1)


@pytest.fixture(scope="module")
def frames() -> list[RenderedFrame]:
    sc = make_scene(5, n_trees=30, bounds=(-20.0, 20.0, -15.0, 15.0))
    r = CameraRenderer(sc, CALIB, style=RenderStyle(), seed=4)
    lane = sc.lanes_north_m[0]
    out = []
    for k, (e, yaw) in enumerate(((-15.0, 5.0), (-8.0, 20.0))):
        eye = np.array([e, lane, float(sc.terrain.height(np.array(e), np.array(lane))) + 0.9])
        out.append(r.render(look_pose(eye, yaw), eye, k))
    assert all(len(f.labels) >= 5 for f in out)
    return out


def raster(poly: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose centres (u + 0.5, v + 0.5) fall inside the polygon (pixel-edge coords)."""
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round((poly - 0.5) * 16).astype(np.int32)], 1, shift=4)
    return m.astype(bool)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_yolo_and_coco_files_parse_back_and_match_the_frames(tmp_path, frames) -> None:
    with LabelWriter(tmp_path, save_images=True) as lw:
        for k, f in enumerate(frames):
            lw.add(T0 + k * 100_000_000, f)
    h, w = frames[0].instance.shape
    coco = json.loads((tmp_path / "labels" / "coco.json").read_text())
    assert [c["name"] for c in coco["categories"]] == ["stem"]
    assert [im["t_ns"] for im in coco["images"]] == [T0, T0 + 100_000_000]
    for k, f in enumerate(frames):
        t_ns = T0 + k * 100_000_000
        kept = [lb for lb in f.labels if lb.visible_px >= lw.min_visible_px]
        assert kept
        # YOLO-seg: one line per kept stem, class 0, normalised polygon
        lines = (tmp_path / "labels" / f"{t_ns}.txt").read_text().splitlines()
        assert len(lines) == len(kept)
        ious = []
        for line, lb in zip(lines, kept, strict=True):
            vals = line.split()
            assert vals[0] == "0"
            xy = np.array([float(v) for v in vals[1:]]).reshape(-1, 2)
            assert xy.shape[0] >= 3 and np.all((xy >= 0) & (xy <= 1))
            poly = xy * [w, h]
            pbox = (*poly.min(axis=0), *poly.max(axis=0))
            assert np.allclose(pbox, lb.box_xyxy, atol=0.5)
            inside, mask = raster(poly, (h, w)), f.instance == lb.tree_id
            assert (inside & mask).sum() >= 0.9 * mask.sum()    # the outline holds the stem
            ious.append(mask_iou(inside, mask))                  # (holes: seen through leaves)
        assert float(np.median(ious)) >= 0.85
        # COCO: boxes, areas, ids and polygons of the same stems
        img = next(im for im in coco["images"] if im["t_ns"] == t_ns)
        assert (img["width"], img["height"]) == (w, h)
        anns = [a for a in coco["annotations"] if a["image_id"] == img["id"]]
        assert [a["tree_id"] for a in anns] == [lb.tree_id for lb in kept]
        for a, lb in zip(anns, kept, strict=True):
            x0, y0, x1, y1 = lb.box_xyxy
            assert a["bbox"] == pytest.approx([x0, y0, x1 - x0, y1 - y0])
            assert a["area"] == lb.visible_px and a["iscrowd"] == 0
            union = np.zeros((h, w), bool)
            for seg in a["segmentation"]:
                union |= raster(np.array(seg).reshape(-1, 2), (h, w))
            mask = f.instance == lb.tree_id
            assert (union & mask).sum() >= 0.9 * mask.sum()
        jpg = cv2.imread(str(tmp_path / img["file_name"]))
        assert jpg is not None and jpg.shape == (h, w, 3)


def test_mask_polygons_follow_pixel_edges() -> None:
    m = np.zeros((20, 30), bool)
    m[4:7, 10:15] = True                     # 5 x 3 block (15 px)
    m[12:18, 2:4] = True                     # a second, smaller part, 2 x 6 (12 px)
    polys = mask_polygons(m, offset=(100, 50))
    assert len(polys) == 2
    big, small = polys
    assert np.allclose([*big.min(axis=0), *big.max(axis=0)], [110, 54, 115, 57], atol=0.26)
    assert np.allclose([*small.min(axis=0), *small.max(axis=0)], [102, 62, 104, 68], atol=0.26)
    single = mask_polygons(np.ones((1, 1), bool), offset=(7, 9))[0]
    assert np.allclose([*single.min(axis=0), *single.max(axis=0)], [7, 9, 8, 10], atol=0.26)


def test_empty_frame_writes_an_empty_label_file(tmp_path, frames) -> None:
    f = frames[0]
    empty = RenderedFrame(rgb=f.rgb, instance=np.zeros_like(f.instance), labels=[])
    with LabelWriter(tmp_path, coco=False) as lw:
        lw.add(T0, empty)
    assert (tmp_path / "labels" / f"{T0}.txt").read_text() == ""
    assert not (tmp_path / "labels" / "coco.json").exists()


def test_bad_stamps_and_closed_writer_raise(tmp_path, frames) -> None:
    lw = LabelWriter(tmp_path)
    with pytest.raises(LabelError, match="non-negative"):
        lw.add(-1, frames[0])
    with pytest.raises(LabelError, match="non-negative"):
        lw.add(1.5, frames[0])  # type: ignore[arg-type]
    lw.add(T0, frames[0])
    with pytest.raises(LabelError, match="already"):
        lw.add(T0, frames[1])
    lw.close()
    with pytest.raises(LabelError, match="closed"):
        lw.add(T0 + 1, frames[1])
    doc = json.loads((tmp_path / "labels" / "coco.json").read_text())
    assert len(doc["images"]) == 1


def test_yolo_lines_hold_every_vertex_as_6_decimal_fractions(tmp_path, frames) -> None:
    """The YOLO text (built from tables of quarter-pixel positions) is exactly "%.6f" of each
    COCO vertex divided by the image size, clipped to 0..1 (single-part stems, where the YOLO
    polygon is the COCO one)."""
    with LabelWriter(tmp_path) as lw:
        lw.add(T0, frames[1])
    lines = (tmp_path / "labels" / f"{T0}.txt").read_text().splitlines()
    anns = json.loads((tmp_path / "labels" / "coco.json").read_text())["annotations"]
    h, w = frames[1].instance.shape
    checked = 0
    for line, ann in zip(lines, anns, strict=True):
        if len(ann["segmentation"]) != 1:
            continue
        xy = np.asarray(ann["segmentation"][0], np.float64).reshape(-1, 2)
        flat = np.clip(xy / np.array([w, h], np.float64), 0.0, 1.0).reshape(-1).tolist()
        assert line == "0 " + " ".join(f"{v:.6f}" for v in flat)
        checked += 1
    assert checked >= 1
    odd = np.array([[0.1, 0.3], [w + 5.0, 2.0], [3.7, h - 0.2]])   # not on quarter pixels
    assert lw._yolo_coords(odd, w, h) == " ".join(
        f"{v:.6f}" for v in np.clip(odd / [w, h], 0.0, 1.0).reshape(-1))
