"""The ONNX detector runtime on ultralytics-layout models built here with onnx.helper.

The models are real (tiny) networks, not canned outputs: per 8 x 8 px cell of the letterboxed
input, class 0 ("stem") scores the mean green, class 1 ("rock") the mean red, boxes are 16 x 16 px
around the cell centre; the segmentation variant adds 2 prototypes at stride 4 (green and red
brightness as logits) and per-box coefficients that select the green one. So a drawn green square
must come back as a "stem" at the right place in pixels of the original image, through letterbox,
decoding, NMS and (for seg) mask assembly.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from edge.perception.detector import (  # noqa: E402
    DetectorConfig,
    OnnxDetector,
    box_iou,
    letterbox,
    nms,
)

S = 64          # model input size
CELL = 8        # cell stride of the tiny model
MASK_STRIDE = 4


def _const(name: str, arr: np.ndarray):
    return helper.make_tensor(name, TensorProto.FLOAT if arr.dtype != np.int64 else
                              TensorProto.INT64, arr.shape, arr.ravel().tolist())


def _cell_means() -> tuple[list, list]:
    """(initializers, nodes) of the tiny models' first layers: ``g`` / ``r``, the input's green
    and red channels, and ``g_cell`` / ``r_cell``, their means per CELL x CELL cell."""
    inits = [_const("ch_g", np.array([1], np.int64)),      # input is RGB: green = channel 1
             _const("ch_g_end", np.array([2], np.int64)),
             _const("ch_r", np.array([0], np.int64)), _const("ch_r_end", np.array([1], np.int64)),
             _const("axis1", np.array([1], np.int64))]
    nodes = [
        helper.make_node("Slice", ["images", "ch_g", "ch_g_end", "axis1"], ["g"]),
        helper.make_node("Slice", ["images", "ch_r", "ch_r_end", "axis1"], ["r"]),
        helper.make_node("AveragePool", ["g"], ["g_cell"], kernel_shape=[CELL, CELL],
                         strides=[CELL, CELL]),
        helper.make_node("AveragePool", ["r"], ["r_cell"], kernel_shape=[CELL, CELL],
                         strides=[CELL, CELL]),
    ]
    return inits, nodes


def tiny_model(seg: bool, names: str = "{0: 'stem', 1: 'rock'}") -> onnx.ModelProto:
    """Ultralytics-layout detect (1 x 6 x N) or segment (1 x 8 x N + 1 x 2 x 16 x 16) model."""
    g = S // CELL
    n = g * g
    ys, xs = np.mgrid[0:g, 0:g]
    boxes = np.stack([xs.ravel() * CELL + CELL / 2, ys.ravel() * CELL + CELL / 2,
                      np.full(n, 16.0), np.full(n, 16.0)]).astype(np.float32)[None]
    inits, nodes = _cell_means()
    inits += [
        _const("boxes", boxes),
        _const("shape_n", np.array([1, 1, n], np.int64)),
        _const("half", np.array(0.5, np.float32)),
        _const("gain", np.array(20.0, np.float32)),
    ]
    nodes += [
        helper.make_node("Reshape", ["g_cell", "shape_n"], ["score_stem"]),
        helper.make_node("Reshape", ["r_cell", "shape_n"], ["score_rock"]),
    ]
    det_inputs = ["boxes", "score_stem", "score_rock"]
    outputs = []
    if seg:
        inits.append(_const("coefs", np.tile(np.array([[1.0], [0.0]], np.float32), (1, n))[None]))
        det_inputs.append("coefs")
        nodes += [
            helper.make_node("Concat", ["g", "r"], ["gr"], axis=1),
            helper.make_node("AveragePool", ["gr"], ["gr4"], kernel_shape=[4, 4],
                             strides=[MASK_STRIDE, MASK_STRIDE]),
            helper.make_node("Sub", ["gr4", "half"], ["gr4c"]),
            helper.make_node("Mul", ["gr4c", "gain"], ["output1"]),
        ]
    nodes.append(helper.make_node("Concat", det_inputs, ["output0"], axis=1))
    c = 4 + 2 + (2 if seg else 0)
    outputs.append(helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, c, n]))
    if seg:
        m = S // MASK_STRIDE
        outputs.append(helper.make_tensor_value_info("output1", TensorProto.FLOAT, [1, 2, m, m]))
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                                      [1, 3, S, S])], outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in {"task": "segment" if seg else "detect", "stride": "32", "batch": "1",
                 "imgsz": f"[{S}, {S}]", "names": names}.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    return model


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_models")
    paths = {}
    for seg in (False, True):
        p = d / f"tiny_{'seg' if seg else 'det'}.onnx"
        onnx.save(tiny_model(seg), str(p))
        paths["seg" if seg else "det"] = p
    return paths


def scene_image() -> tuple[np.ndarray, tuple[int, int, int, int], tuple[int, int, int, int]]:
    """A 150 x 100 BGR image (letterboxed to 64 x 42.7 + padding): a green and a red square."""
    img = np.zeros((100, 150, 3), np.uint8)
    green = (30, 30, 54, 54)     # x1 y1 x2 y2 (pixel edges)
    red = (100, 50, 124, 74)
    img[green[1]:green[3], green[0]:green[2], 1] = 255
    img[red[1]:red[3], red[0]:red[2], 2] = 255
    return img, green, red


def _near(box, ref, tol):
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    rx, ry = (ref[0] + ref[2]) / 2, (ref[1] + ref[3]) / 2
    return abs(cx - rx) <= tol and abs(cy - ry) <= tol


def test_detect_layout_finds_both_classes_in_original_pixels(models):
    det = OnnxDetector(models["det"], DetectorConfig(score_threshold=0.5, iou_threshold=0.3))
    assert det.layout.task == "detect" and det.layout.input_hw == (S, S)
    img, green, red = scene_image()
    found = det.detect(img)
    labels = sorted(d.label for d in found)
    assert labels == ["rock", "stem"]
    scale = S / 150                    # one input cell = 8 / scale = 18.75 original px
    tol = CELL / scale
    stem = next(d for d in found if d.label == "stem")
    rock = next(d for d in found if d.label == "rock")
    assert _near(stem.box_xyxy, green, tol) and _near(rock.box_xyxy, red, tol)
    # box size: 16 input px = 37.5 original px
    assert stem.width_px == pytest.approx(16 / scale, abs=0.01)
    assert stem.mask is None
    for d in found:
        x1, y1, x2, y2 = d.box_xyxy
        assert 0 <= x1 < x2 <= 150 and 0 <= y1 < y2 <= 100


def test_segment_layout_masks_cover_the_object(models):
    det = OnnxDetector(models["seg"], DetectorConfig(score_threshold=0.5, iou_threshold=0.3))
    assert det.layout.task == "segment" and det.layout.n_masks == 2
    img, green, _ = scene_image()
    stem = next(d for d in det.detect(img) if d.label == "stem")
    assert stem.mask is not None and stem.mask.shape == (100, 150)
    truth = np.zeros((100, 150), bool)
    truth[green[1]:green[3], green[0]:green[2]] = True
    inter = np.logical_and(stem.mask, truth).sum()
    union = np.logical_or(stem.mask, truth).sum()
    # the mask is cut to the 37.5 px box around a cell centre, the square is 24 px
    assert inter / union > 0.6
    assert not stem.mask[:, 100:].any()     # nothing where the red square is


def test_edge_detect_json_runs_a_user_export_unchanged(models, tmp_path):
    import cv2

    img, green, _ = scene_image()
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), img)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 not really a jpeg")
    cmd = [sys.executable, "-m", "edge.cli.main", "detect", str(good), str(bad),
           "--model", str(models["det"]), "--json", "--conf", "0.5"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr             # the broken image is reported ...
    assert "broken.jpg" in out.stderr
    res = json.loads(out.stdout)                       # ... and the good one still comes out
    assert [r["image"] for r in res] == [str(good)]
    r = res[0]
    assert (r["width"], r["height"]) == (150, 100)
    assert set(r["detections"][0]) == {"box", "score", "label"}
    stems = [d for d in r["detections"] if d["label"] == "stem"]
    assert len(stems) == 1 and _near(stems[0]["box"], green, CELL * 150 / S)


def test_edge_detect_missing_model_is_exit_2(tmp_path):
    import cv2

    p = tmp_path / "x.png"
    cv2.imwrite(str(p), np.zeros((10, 10, 3), np.uint8))
    out = subprocess.run([sys.executable, "-m", "edge.cli.main", "detect", str(p), "--model",
                          str(tmp_path / "nope.onnx")], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "nope.onnx" in out.stderr


def end2end_model() -> onnx.ModelProto:
    """An end-to-end export (YOLOv10 / YOLO26 style): 1 x N x 6 rows x1 y1 x2 y2 score class,
    score = mean green of the cell, class 0, boxes 16 x 16 px around the cell centre."""
    g = S // CELL
    n = g * g
    ys, xs = np.mgrid[0:g, 0:g]
    cx, cy = xs.ravel() * CELL + CELL / 2, ys.ravel() * CELL + CELL / 2
    xyxy = np.stack([cx - 8, cy - 8, cx + 8, cy + 8]).astype(np.float32)[None]
    inits = [_const("xyxy", xyxy), _const("cls", np.zeros((1, 1, n), np.float32)),
             _const("ch_g", np.array([1], np.int64)), _const("ch_g_end", np.array([2], np.int64)),
             _const("axis1", np.array([1], np.int64)),
             _const("shape_n", np.array([1, 1, n], np.int64))]
    nodes = [
        helper.make_node("Slice", ["images", "ch_g", "ch_g_end", "axis1"], ["g"]),
        helper.make_node("AveragePool", ["g"], ["g_cell"], kernel_shape=[CELL, CELL],
                         strides=[CELL, CELL]),
        helper.make_node("Reshape", ["g_cell", "shape_n"], ["score"]),
        helper.make_node("Concat", ["xyxy", "score", "cls"], ["rows"], axis=1),
        helper.make_node("Transpose", ["rows"], ["output0"], perm=[0, 2, 1]),
    ]
    graph = helper.make_graph(
        nodes, "e2e", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, n, 6])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in {"task": "detect", "stride": "32", "imgsz": f"[{S}, {S}]", "end2end": "True",
                 "names": "{0: 'stem'}"}.items():
        model.metadata_props.add(key=k, value=v)
    return model


def test_end2end_layout_is_decoded_without_nms(tmp_path):
    p = tmp_path / "e2e.onnx"
    onnx.save(end2end_model(), str(p))
    det = OnnxDetector(p, DetectorConfig(score_threshold=0.5))
    assert det.layout.end2end
    img, green, _ = scene_image()
    found = det.detect(img)
    assert [d.label for d in found] == ["stem"]
    assert _near(found[0].box_xyxy, green, CELL * 150 / S)
    assert found[0].width_px == pytest.approx(16 * 150 / S, abs=0.01)


def dynamic_model(stride: int = 8) -> onnx.ModelProto:
    """The detect model of ``tiny_model`` with a dynamic input H x W (``yolo export
    dynamic=True``): the cell centres come from the size of the pooled score map."""
    inits, nodes = _cell_means()
    inits += [
        _const("flat", np.array([1, 1, -1], np.int64)),
        _const("i2", np.array(2, np.int64)), _const("i3", np.array(3, np.int64)),
        _const("zero", np.array(0, np.int64)), _const("one", np.array(1, np.int64)),
        _const("cell", np.array(float(CELL), np.float32)),
        _const("half_cell", np.array(CELL / 2, np.float32)),
        _const("side", np.array(16.0, np.float32)), _const("nil", np.array(0.0, np.float32)),
        _const("ax0", np.array([0], np.int64)), _const("ax1", np.array([1], np.int64)),
    ]
    nodes += [
        helper.make_node("Shape", ["g_cell"], ["shp"]),
        helper.make_node("Gather", ["shp", "i2"], ["gh"]),
        helper.make_node("Gather", ["shp", "i3"], ["gw"]),
        helper.make_node("Range", ["zero", "gh", "one"], ["ys_i"]),
        helper.make_node("Range", ["zero", "gw", "one"], ["xs_i"]),
        helper.make_node("Cast", ["ys_i"], ["ys_f"], to=TensorProto.FLOAT),
        helper.make_node("Cast", ["xs_i"], ["xs_f"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["ys_f", "cell"], ["ys_s"]),
        helper.make_node("Mul", ["xs_f", "cell"], ["xs_s"]),
        helper.make_node("Add", ["ys_s", "half_cell"], ["ys"]),
        helper.make_node("Add", ["xs_s", "half_cell"], ["xs"]),
        helper.make_node("Unsqueeze", ["ys", "ax1"], ["ys_col"]),       # (gh, 1)
        helper.make_node("Unsqueeze", ["xs", "ax0"], ["xs_row"]),       # (1, gw)
        helper.make_node("Add", ["ys_col", "xs_row"], ["sum"]),          # (gh, gw)
        helper.make_node("Mul", ["sum", "nil"], ["zeros"]),
        helper.make_node("Add", ["zeros", "xs_row"], ["cx2"]),
        helper.make_node("Add", ["zeros", "ys_col"], ["cy2"]),
        helper.make_node("Add", ["zeros", "side"], ["wh2"]),
        helper.make_node("Reshape", ["cx2", "flat"], ["cx"]),
        helper.make_node("Reshape", ["cy2", "flat"], ["cy"]),
        helper.make_node("Reshape", ["wh2", "flat"], ["wh"]),
        helper.make_node("Reshape", ["g_cell", "flat"], ["score_stem"]),
        helper.make_node("Reshape", ["r_cell", "flat"], ["score_rock"]),
        helper.make_node("Concat", ["cx", "cy", "wh", "wh", "score_stem", "score_rock"],
                         ["output0"], axis=1),
    ]
    graph = helper.make_graph(
        nodes, "tiny_dynamic",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, "height", "width"])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 6, "anchors"])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in {"task": "detect", "stride": str(stride), "batch": "1", "imgsz": f"[{S}, {S}]",
                 "names": "{0: 'stem', 1: 'rock'}"}.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    return model


def test_dynamic_input_model_gets_the_rect_letterbox(models, tmp_path):
    p = tmp_path / "dynamic.onnx"
    onnx.save(dynamic_model(stride=8), str(p))
    cfg = DetectorConfig(score_threshold=0.5, iou_threshold=0.3)
    det, square = OnnxDetector(p, cfg), OnnxDetector(models["det"], cfg)
    assert det.layout.dynamic_hw and not square.layout.dynamic_hw
    img, green, red = scene_image()
    x, lb = det.letterbox(img)
    # 150 x 100 at 64 across: 64 x 43 of content, padded to the next multiple of 8 only
    assert x.shape == (1, 3, 48, 64) and lb.input_hw == (48, 64)
    found = {d.label: d for d in det.detect(img)}
    ref = {d.label: d for d in square.detect(img)}
    assert sorted(found) == ["rock", "stem"]
    tol = CELL * 150 / S          # one cell in original pixels: the grids differ by the padding
    assert _near(found["stem"].box_xyxy, green, tol) and _near(found["rock"].box_xyxy, red, tol)
    for label in ref:
        assert found[label].width_px == pytest.approx(ref[label].width_px, abs=0.01)


def test_non_ultralytics_output_is_rejected(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["y"])], "id",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8, 8])])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    p = tmp_path / "id.onnx"
    onnx.save(m, str(p))
    from edge.errors import InputError

    with pytest.raises(InputError, match="ultralytics"):
        OnnxDetector(p)


def _greedy(boxes, scores, thr):
    order = list(np.argsort(-scores, kind="stable"))
    keep = []
    while order:
        i = order.pop(0)
        keep.append(i)
        order = [j for j in order if box_iou(boxes[[i]], boxes[[j]])[0, 0] <= thr]
    return np.array(keep, np.int64)


@pytest.mark.parametrize("seed", range(6))
def test_nms_equals_greedy_suppression(seed):
    rng = np.random.default_rng(seed)
    n = 60
    xy = rng.uniform(0, 100, (n, 2))
    wh = rng.uniform(5, 40, (n, 2))
    boxes = np.concatenate([xy, xy + wh], 1)
    scores = rng.uniform(0, 1, n)
    for thr in (0.3, 0.5, 0.7):
        np.testing.assert_array_equal(nms(boxes, scores, thr), _greedy(boxes, scores, thr))


def test_nms_keeps_overlapping_boxes_of_different_classes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10.0]])
    scores = np.array([0.9, 0.8, 0.7])
    assert list(nms(boxes, scores, 0.5)) == [0]
    assert sorted(nms(boxes, scores, 0.5, np.array([0, 1, 0]))) == [0, 1]


@pytest.mark.parametrize("stride", [None, 32])
@pytest.mark.parametrize("hw", [(800, 1280), (480, 640), (1280, 720), (64, 64)])
def test_letterbox_maps_pixels_as_the_decoder_inverts(hw, stride):
    h, w = hw
    img = np.zeros((h, w, 3), np.uint8)
    u, v = int(w * 0.3), int(h * 0.7)
    img[v, u] = (0, 0, 255)                         # one red pixel (BGR)
    x, lb = letterbox(img, (320, 320), stride)
    # rect (a dynamic-input model): padded only to the next multiple of the stride
    expect = {None: (320, 320), 32: {(800, 1280): (224, 320), (480, 640): (256, 320),
                                     (1280, 720): (320, 192), (64, 64): (320, 320)}[hw]}[stride]
    assert x.shape == (1, 3, *expect) and lb.input_hw == expect and x.dtype == np.float32
    # padding is grey 114 and the content keeps its aspect
    assert x[0, :, 0, 0] == pytest.approx([114 / 255] * 3) or lb.pad_x == 0 == lb.pad_y
    r = x[0, 0] - x[0, 2]                           # red minus blue in RGB order
    vy, ux = np.unravel_index(np.argmax(r), r.shape)
    assert ux == pytest.approx((u + 0.5) * lb.scale + lb.pad_x, abs=1.0)
    assert vy == pytest.approx((v + 0.5) * lb.scale + lb.pad_y, abs=1.0)
