"""``edge model quantize IN.onnx --calib REC.mcap --out OUT.onnx [--frames N]``: static INT8
(QDQ, per-channel) quantization of an ultralytics-layout detector, calibrated on camera frames of
a recording (``edge.perception.quantize``). Prints one JSON summary line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from edge.errors import InputError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("model", help="detector model tools (quantize)")
    sub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    q = sub.add_parser("quantize", help="static INT8 QDQ quantization calibrated on a recording")
    q.add_argument("model_in", metavar="IN.onnx", type=Path, help="FP32 ONNX model")
    q.add_argument("--calib", required=True, type=Path, metavar="REC.mcap",
                   help="recording whose camera frames calibrate the activation ranges")
    q.add_argument("--out", required=True, type=Path, metavar="OUT.onnx")
    q.add_argument("--frames", type=int, default=64, metavar="N",
                   help="calibration frames, spread evenly over the recording (default 64)")
    q.set_defaults(func=run_quantize)


def run_quantize(args: argparse.Namespace) -> int:
    from edge.perception.quantize import calibration_frames, quantize_model

    if args.frames < 1:
        raise InputError("--frames must be >= 1")
    if args.out.resolve() == args.model_in.resolve():
        raise InputError(f"{args.out}: --out must differ from the input model")
    frames = calibration_frames(args.calib, args.frames)
    summary = quantize_model(args.model_in, args.out, frames)
    summary["calib"] = str(args.calib)
    print(json.dumps(summary))
    return 0
