"""The committed stem detectors (models/stem_detector.onnx, models/stem_detector_int8.onnx) on a
frame the simulator renders here (a scene seed and style outside the training split)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from edge.perception.detector import (
    MODELS_DIR,
    DetectorConfig,
    OnnxDetector,
    box_iou,
    default_model_path,
)

FP32 = MODELS_DIR / "stem_detector.onnx"
INT8 = MODELS_DIR / "stem_detector_int8.onnx"


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    """A 1280 x 800 JPEG of scene 7 (training uses seeds 10000+), and its stem labels."""
    import cv2

    from drivers.messages import CameraCalibration
    from edge.sim.camera import CameraRenderer, RenderStyle, encode_jpeg
    from edge.sim.scene import make_scene

    scene = make_scene(7)
    calib = CameraCalibration(1280, 800, 800.0, 800.0, 640.0, 400.0, (0.0,) * 5)
    r = CameraRenderer(scene, calib, style=RenderStyle.random(np.random.default_rng(7)), seed=7)
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # looking east
    lane = float(scene.lanes_north_m[0])
    z = float(np.asarray(scene.terrain.height(np.array([-20.0]), np.array([lane]))).reshape(-1)[0])
    f = r.render(R, np.array([-20.0, lane, z + 0.9]), 0)
    path = tmp_path_factory.mktemp("frame") / "frame.jpg"
    path.write_bytes(encode_jpeg(f.rgb))
    gt = np.array([lab.box_xyxy for lab in f.labels], np.float64).reshape(-1, 4)
    wide = ((gt[:, 2] - gt[:, 0]) >= 16) & ((gt[:, 3] - gt[:, 1]) >= 64)
    assert wide.sum() >= 3, "the test frame should show several near stems"
    return {"path": path, "gt": gt[wide], "bgr": cv2.imread(str(path))}


def test_committed_models_exist_small_and_in_ultralytics_layout():
    assert default_model_path() == INT8
    for p in (FP32, INT8):
        assert p.is_file() and p.stat().st_size <= 10 * 1024 * 1024
        det = OnnxDetector(p)
        assert det.layout.task == "detect" and det.layout.input_hw == (640, 640)
        assert det.layout.dynamic_hw and det.names == {0: "stem"}
        # a dynamic input: a 1280 x 800 frame runs at 640 x 416 (rect), a square one at 640
        x, _ = det.letterbox(np.zeros((800, 1280, 3), np.uint8))
        assert x.shape == (1, 3, 416, 640)
        for hw, n in (((416, 640), 52 * 80 + 26 * 40 + 13 * 20), ((640, 640), 8400)):
            out = det.session.run(None, {det.layout.input_name: np.zeros((1, 3, *hw),
                                                                         np.float32)})[0]
            assert out.shape == (1, 5, n)     # cells of P3 + P4 + P5, row-major


def test_edge_detect_finds_the_near_stems_of_a_simulated_jpeg(frame):
    res = subprocess.run([sys.executable, "-m", "edge.cli.main", "detect", str(frame["path"]),
                          "--json"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out[0]["width"] == 1280 and out[0]["height"] == 800
    boxes = np.array([d["box"] for d in out[0]["detections"]]).reshape(-1, 4)
    assert all(d["label"] == "stem" for d in out[0]["detections"])
    gt = frame["gt"]
    found = (box_iou(gt, boxes) >= 0.5).any(axis=1) if len(boxes) else np.zeros(len(gt), bool)
    assert found.mean() >= 0.6, f"found {found.sum()} of {len(gt)} near stems"


def test_int8_agrees_with_fp32(frame):
    cfg = DetectorConfig(score_threshold=0.3)
    a = OnnxDetector(FP32, cfg).detect(frame["bgr"])
    b = OnnxDetector(INT8, cfg).detect(frame["bgr"])
    assert len(a) > 0 and len(b) > 0
    ba = np.array([d.box_xyxy for d in a])
    bb = np.array([d.box_xyxy for d in b])
    matched = (box_iou(ba, bb) >= 0.5).any(axis=1)
    assert matched.mean() >= 0.7
