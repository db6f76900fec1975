"""Static INT8 quantization (edge.perception.quantize, `edge model quantize`) of a small conv
detector in the ultralytics layout, calibrated on the camera frames of a real MCAP recording."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402
from PIL import Image  # noqa: E402

from drivers.messages import CameraCalibration, CameraFrame, NmeaSentence  # noqa: E402
from edge.errors import InputError  # noqa: E402
from edge.perception.detector import DetectorConfig, OnnxDetector, letterbox  # noqa: E402
from edge.perception.quantize import calibration_frames, quantize_model  # noqa: E402
from edge.recording.recorder import Recorder  # noqa: E402

S = 64


def conv_model(seed: int = 0) -> onnx.ModelProto:
    """Three 3x3 stride-2 conv+ReLU layers and a 1x1 head (stride 8, 64 cells), decode tail:
    sigmoid boxes scaled to pixels and a sigmoid class score, output 1 x 5 x 64."""
    rng = np.random.default_rng(seed)
    inits, nodes = [], []
    c_in = 3
    x = "images"
    for i, c in enumerate((8, 16, 16)):
        w = rng.normal(0, np.sqrt(2 / (9 * c_in)), (c, c_in, 3, 3)).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"w{i}"),
                  numpy_helper.from_array(rng.normal(0, 0.1, c).astype(np.float32), f"b{i}")]
        nodes += [helper.make_node("Conv", [x, f"w{i}", f"b{i}"], [f"c{i}"], kernel_shape=[3, 3],
                                   strides=[2, 2], pads=[1, 1, 1, 1]),
                  helper.make_node("Relu", [f"c{i}"], [f"r{i}"])]
        x, c_in = f"r{i}", c
    inits += [numpy_helper.from_array(rng.normal(0, 0.3, (5, c_in, 1, 1)).astype(np.float32),
                                      "wh"),
              numpy_helper.from_array(np.zeros(5, np.float32), "bh"),
              numpy_helper.from_array(np.array([1, 5, 64], np.int64), "shape"),
              numpy_helper.from_array(np.array([4, 1], np.int64), "split"),
              numpy_helper.from_array(np.array(float(S), np.float32), "size")]
    nodes += [
        helper.make_node("Conv", [x, "wh", "bh"], ["head"], kernel_shape=[1, 1]),
        helper.make_node("Reshape", ["head", "shape"], ["flat"]),
        helper.make_node("Split", ["flat", "split"], ["raw_box", "raw_cls"], axis=1),
        helper.make_node("Sigmoid", ["raw_box"], ["box01"]),
        helper.make_node("Mul", ["box01", "size"], ["box"]),
        helper.make_node("Sigmoid", ["raw_cls"], ["cls"]),
        helper.make_node("Concat", ["box", "cls"], ["output0"], axis=1),
    ]
    graph = helper.make_graph(
        nodes, "conv_det",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 5, 64])], inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in {"task": "detect", "stride": "8", "imgsz": f"[{S}, {S}]",
                 "names": "{0: 'stem'}"}.items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    return m


def _jpeg(rng: np.random.Generator) -> bytes:
    """A 160 x 100 textured frame: smooth noise with a few vertical bars."""
    base = rng.normal(110, 40, (10, 16, 3)).clip(0, 255).astype(np.uint8)
    img = np.asarray(Image.fromarray(base).resize((160, 100), Image.Resampling.BILINEAR)).copy()
    for x in rng.integers(0, 150, 3):
        img[:, x:x + 8] = rng.integers(0, 255, 3)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("quant")
    model = d / "conv.onnx"
    onnx.save(conv_model(), str(model))
    rng = np.random.default_rng(1)
    calib = CameraCalibration(160, 100, 100.0, 100.0, 80.0, 50.0)
    rec = d / "cam.mcap"
    t0 = 1_780_000_000_000_000_000
    with Recorder(rec) as r:
        for i in range(12):
            t = t0 + i * 100_000_000
            r.push(CameraFrame(t + 30_000_000, t, _jpeg(rng), "jpeg", calib))
            r.push(NmeaSentence(t + 1, t, b"$GPGGA,,,,,,0,,,,,,,,*66"))
    empty = d / "nocam.mcap"
    with Recorder(empty) as r:
        r.push(NmeaSentence(t0, t0, b"$GPGGA,,,,,,0,,,,,,,,*66"))
    out = d / "conv_int8.onnx"
    summary = quantize_model(model, out, calibration_frames(rec, 8))
    return {"model": model, "rec": rec, "empty": empty, "int8": out, "summary": summary}


def test_calibration_frames_are_spread_over_the_camera_channel(files):
    frames = calibration_frames(files["rec"], 4)
    assert len(frames) == 4
    assert all(f.shape == (100, 160, 3) and f.dtype == np.uint8 for f in frames)
    # evenly spread: first and last frame of the recording are both in
    every = calibration_frames(files["rec"], 100)
    assert len(every) == 12
    np.testing.assert_array_equal(frames[0], every[0])
    np.testing.assert_array_equal(frames[-1], every[-1])


def test_recording_without_camera_is_an_input_error(files):
    with pytest.raises(InputError, match="no camera frames"):
        calibration_frames(files["empty"], 8)


def test_quantized_graph_is_qdq_per_channel_with_a_float_tail(files):
    m = onnx.load(str(files["int8"]))
    ops = [n.op_type for n in m.graph.node]
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    weight_dq = [n for n in m.graph.node if n.op_type == "DequantizeLinear"
                 and n.input[0] in inits and inits[n.input[0]].ndim == 4]
    assert len(weight_dq) == 4                               # every conv weight
    for n in weight_dq:
        w = inits[n.input[0]]
        assert w.dtype == np.int8
        assert inits[n.input[1]].shape == (w.shape[0],)      # one scale per output channel
    producer = {o: n for n in m.graph.node for o in n.output}
    assert producer["output0"].op_type == "Concat"
    # the decode tail after the head conv stays float: no QuantizeLinear fed by it
    tail_q = [n for n in m.graph.node if n.op_type == "QuantizeLinear"
              and producer.get(n.input[0]) is not None
              and producer[n.input[0]].op_type in ("Sigmoid", "Mul", "Split", "Reshape")]
    assert tail_q == []
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["names"] == "{0: 'stem'}" and meta["imgsz"] == f"[{S}, {S}]"


def test_int8_outputs_track_fp32_and_run_through_the_detector(files):
    fp32 = OnnxDetector(files["model"], DetectorConfig(score_threshold=0.0))
    int8 = OnnxDetector(files["int8"], DetectorConfig(score_threshold=0.0))
    assert int8.layout == fp32.layout
    frame = calibration_frames(files["rec"], 12)[5]
    x, _ = letterbox(frame, (S, S))
    a = fp32.session.run(None, {"images": x})[0]
    b = int8.session.run(None, {"images": x})[0]
    assert a.shape == b.shape == (1, 5, 64)
    assert np.max(np.abs(a[0, 4] - b[0, 4])) < 0.08           # scores
    assert np.max(np.abs(a[0, :4] - b[0, :4])) < 0.08 * S     # box coordinates, px
    assert np.corrcoef(a[0, 4], b[0, 4])[0, 1] > 0.9
    assert len(int8.detect(frame)) > 0


def test_cli_quantize(files, tmp_path):
    out = tmp_path / "cli_int8.onnx"
    cmd = [sys.executable, "-m", "edge.cli.main", "model", "quantize", str(files["model"]),
           "--calib", str(files["rec"]), "--out", str(out), "--frames", "6"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 6 and out.is_file()
    OnnxDetector(out)
    bad = subprocess.run([*cmd[:-4], "--calib", str(files["empty"]), "--out",
                          str(tmp_path / "x.onnx")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nocam.mcap" in bad.stderr
