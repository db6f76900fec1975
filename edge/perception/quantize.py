"""Static INT8 quantization of an ultralytics-layout detector, calibrated on a recording's frames.

``quantize_model(in, out, frames)``: onnxruntime.quantization in QDQ format, weights INT8 per
output channel, activations UINT8 (the U8S8 pair x86 kernels run fastest, VNNI included), MinMax
calibration on letterboxed frames exactly as ``OnnxDetector`` feeds them. The decode tail - every
node after the last convolution on its path (box decoding, sigmoid, concatenation of the levels)
- stays in float, so coordinates and scores keep full precision; the metadata (names, imgsz,
stride, task) is copied over so the quantized model runs through ``OnnxDetector`` unchanged.

``calibration_frames(rec.mcap, n)``: up to ``n`` frames spread evenly over the camera channel(s)
(``sensor_msgs/msg/CompressedImage``) of an MCAP recording, edge's own or a rosbag2 one, decoded
to BGR. Needs the ``onnx`` package (extra ``model``).
"""

from __future__ import annotations

import io
import logging
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from edge.errors import EdgeError, InputError
from edge.perception.detector import inspect_model, letterbox

log = logging.getLogger(__name__)

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"


def decode_image(data: bytes, source: str) -> np.ndarray:
    """H x W x 3 uint8 BGR of JPEG/PNG bytes; InputError naming ``source`` if undecodable."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(f"{source}: not a readable JPEG/PNG image ({exc})") from exc
    return np.ascontiguousarray(rgb[..., ::-1])


def calibration_frames(recording: str | Path, n: int = 64) -> list[np.ndarray]:
    """Up to ``n`` BGR frames spread evenly over the recording's compressed-image channel(s).

    Undecodable frames are skipped and counted in the log; a recording without any camera frame
    raises InputError."""
    from mcap_ros2.decoder import DecoderFactory

    from edge.recording.reader import RecordingReader

    payloads: list[bytes] = []
    factory = DecoderFactory()
    decoders: dict[int, object] = {}
    with RecordingReader(recording) as reader:
        reader.prelude()
        for channel, message in reader.messages():
            if channel.id not in decoders:
                schema = reader.schema_of(channel)
                ok = schema is not None and schema.name == COMPRESSED_IMAGE
                decoders[channel.id] = (factory.decoder_for(channel.message_encoding, schema)
                                        if ok else None)
            dec = decoders[channel.id]
            if dec is not None:
                payloads.append(message.data)
    if not payloads:
        raise InputError(f"{recording}: no camera frames ({COMPRESSED_IMAGE} messages) to "
                         "calibrate on; record with the camera on")
    pick = np.unique(np.linspace(0, len(payloads) - 1, min(n, len(payloads))).round().astype(int))
    dec = next(d for d in decoders.values() if d is not None)
    frames, bad = [], 0
    for i in pick:
        try:
            frames.append(decode_image(bytes(dec(payloads[i]).data), f"{recording} frame {i}"))
        except Exception as exc:  # a corrupt message or image costs that frame
            bad += 1
            log.warning("calibration: skipped frame %d of %s: %s", i, recording, exc)
    if not frames:
        raise InputError(f"{recording}: none of the {len(pick)} camera frames could be decoded")
    log.info("calibration: %d frames from %s (%d skipped)", len(frames), recording, bad)
    return frames


def decode_tail(model) -> list[str]:
    """Names of the nodes after the last Conv on every path to the outputs (the decode tail)."""
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for t in node.input:
            consumers.setdefault(t, []).append(node)
    reaches_conv: dict[str, bool] = {}

    def feeds_conv(node) -> bool:
        key = node.name or id(node)
        if key in reaches_conv:
            return reaches_conv[key]
        reaches_conv[key] = False          # cycle guard (graphs are DAGs)
        r = any(c.op_type == "Conv" or feeds_conv(c) for t in node.output
                for c in consumers.get(t, []))
        reaches_conv[key] = r
        return r

    import sys

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    return [n.name for n in model.graph.node if n.op_type != "Conv" and not feeds_conv(n)]


class _Frames:
    """onnxruntime CalibrationDataReader over letterboxed frames."""

    def __init__(self, input_name: str, hw: tuple[int, int], frames: Sequence[np.ndarray],
                 stride: int | None = None):
        self._it = iter([{input_name: letterbox(f, hw, stride)[0]} for f in frames])

    def get_next(self):
        return next(self._it, None)


def quantize_model(model_in: str | Path, model_out: str | Path,
                   frames: Sequence[np.ndarray]) -> dict[str, object]:
    """Write the static INT8 QDQ model of ``model_in`` to ``model_out``; returns a summary."""
    try:
        import onnx
        import onnxruntime as ort
        from onnxruntime.quantization import (
            CalibrationDataReader,
            CalibrationMethod,
            QuantFormat,
            QuantType,
            quantize_static,
        )
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as exc:
        raise EdgeError(f"quantization needs the onnx package ({exc}); pip install 'edge[model]'"
                        ) from exc
    model_in, model_out = Path(model_in), Path(model_out)
    if not model_in.is_file():
        raise InputError(f"{model_in}: no such model file")
    if not frames:
        raise InputError("no calibration frames")
    try:
        session = ort.InferenceSession(str(model_in), providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise InputError(f"{model_in}: not a loadable ONNX model ({exc})") from exc
    layout = inspect_model(session, model_in)
    src = onnx.load(str(model_in))
    meta = {p.key: p.value for p in src.metadata_props}
    with tempfile.TemporaryDirectory(prefix="edge_quant_") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model_in), str(pre), skip_symbolic_shape=True)
        graph_model = onnx.load(str(pre))
        taken = {n.name for n in graph_model.graph.node if n.name}
        for i, node in enumerate(graph_model.graph.node):   # exclusion goes by node name
            if not node.name:
                name = f"{node.op_type}_{i}"
                while name in taken:
                    name += "_"
                node.name = name
                taken.add(name)
        onnx.save(graph_model, str(pre))
        exclude = decode_tail(graph_model)

        class Reader(_Frames, CalibrationDataReader):
            pass

        quantize_static(
            str(pre), str(model_out), Reader(layout.input_name, layout.input_hw, frames,
                                    layout.stride if layout.dynamic_hw else None),
            quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=exclude,
        )
    out = onnx.load(str(model_out))
    del out.metadata_props[:]
    for k, v in meta.items():
        out.metadata_props.add(key=k, value=v)
    onnx.save(out, str(model_out))
    return {"in": str(model_in), "out": str(model_out), "frames": len(frames),
            "excluded_tail_nodes": len(exclude), "bytes": model_out.stat().st_size}
