"""The stem detector's training-side code at a larger input: the counting rule stays defined in
reference pixels (1280-wide frame / 4) whatever the input size, the per-height breakdown finds
too-tall boxes, the 640 training augmentation keeps boxes on their pixels, and a StemNet exported
at 640 runs through the runtime in the ultralytics layout (8400 anchors, imgsz metadata)."""

from __future__ import annotations

import numpy as np
import pytest

from models.stem_detector import metrics


def _frames(scale: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Two frames at ``scale`` x reference px: a wide stem found, a thin one (3 ref px wide,
    not counted) matched, a short stem whose detection is twice its height."""
    gt1 = np.array([[10, 10, 30, 200], [100, 50, 103, 150]], float)
    det1 = np.array([[11, 12, 30, 196], [100, 50, 103, 150]], float)
    gt2 = np.array([[50, 100, 60, 130]], float)                   # 30 px tall
    det2 = np.array([[50, 70, 60, 130]], float)                   # 60 px tall: IoU 0.5
    return [(det1 * scale, np.array([0.9, 0.8]), gt1 * scale),
            (det2 * scale, np.array([0.6]), gt2 * scale)]


def test_counting_rule_is_in_reference_pixels():
    ref = metrics.summary(_frames(1.0))
    assert ref["n_stems"] == 2                       # the 3 px wide stem is not counted
    # the same frames at a 640 input, scaled back by REF_PX / 640, give the same figures
    r = metrics.REF_PX / 640
    scaled = [(d * r, s, g * r) for d, s, g in _frames(640 / metrics.REF_PX)]
    assert metrics.summary(scaled) == ref
    # unscaled 640-input boxes would count the thin stem (6 px wide): the caller must scale
    assert metrics.summary(_frames(2.0))["n_stems"] == 3


def test_by_height_reports_too_tall_boxes():
    rows = metrics.by_height(_frames(1.0))
    short = next(r for r in rows if r["h_min"] == 16.0)
    tall = next(r for r in rows if r["h_min"] == 96.0)
    assert short["n"] == 1 and short["median_h_ratio"] == pytest.approx(2.0)
    assert short["found_iou50"] == 1.0                # IoU exactly 0.5
    assert tall["n"] == 1 and tall["median_h_ratio"] == pytest.approx(184 / 190)
    assert sum(r["n"] for r in rows) == 2


def test_augment_at_640_keeps_boxes_on_their_pixels():
    cv2 = pytest.importorskip("cv2")
    pytest.importorskip("torch")
    from models.stem_detector.train import augment

    img = np.full((640, 640, 3), 114, np.uint8)
    box = np.array([[300, 150, 340, 500]], np.float32)
    cv2.rectangle(img, (300, 150), (339, 499), (0, 255, 0), -1)
    rng = np.random.default_rng(3)
    checked = ok = 0
    for _ in range(40):
        out, b = augment(img, box, rng, 384)
        assert out.shape == (384, 384, 3)
        if len(b) == 0:
            continue
        x1, y1, x2, y2 = np.round(b[0]).astype(int)
        inner = out[y1 + 4:y2 - 4, x1 + 4:x2 - 4].astype(float)
        if inner.size == 0:
            continue
        outside = np.ones(out.shape[:2], bool)
        outside[max(y1 - 4, 0):y2 + 4, max(x1 - 4, 0):x2 + 4] = False
        bg = np.median(out[outside].astype(float), axis=0)
        # the kept box holds the drawn stem, not background (photometric jitter, grayscale and
        # random occluders aside: most samples)
        checked += 1
        ok += np.median(np.abs(inner - bg).sum(-1)) > 30
    assert checked >= 10 and ok >= 0.8 * checked


def test_stemnet_exported_at_640_runs_in_the_runtime(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import torch

    from edge.perception.detector import OnnxDetector
    from models.stem_detector.export import export
    from models.stem_detector.model import StemNet

    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    torch.save(StemNet().state_dict(), weights)
    out = tmp_path / "m.onnx"
    export(weights, out, 640)
    det = OnnxDetector(out)
    assert det.layout.input_hw == (640, 640) and det.names == {0: "stem"}
    assert det.session.get_outputs()[0].shape == [1, 5, 8400]
    raw, lb = det.infer(np.zeros((800, 1280, 3), np.uint8))
    assert raw[0].shape == (1, 5, 8400)
    assert lb.scale == pytest.approx(0.5) and lb.pad_y == pytest.approx(120.0)
