"""``edge detect IMAGE... [--model F] [--json]``: the stem detector on image files.

Default model: the committed INT8 detector ``models/stem_detector_int8.onnx``; ``--model`` takes
any ultralytics-layout ONNX export (detect or segment). ``--json`` prints one JSON array
(CONTRACT): ``[{"image": PATH, "width": W, "height": H, "detections": [{"box": [x1, y1, x2,
y2], "score": S, "label": "stem"}]}]``, boxes in pixels of the original image. Without
``--json`` one line per detection. ``--masks DIR`` writes each instance mask of a segmentation
model as ``DIR/<image stem>_<k>.png`` (0/255).

An unreadable image is skipped with a message naming it, the other images are still processed,
and the exit status is then 2; a missing or unusable model is exit 2 too.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from edge.errors import InputError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("detect", help="detect stems in images (boxes, scores, masks)")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="JPEG or PNG files")
    p.add_argument("--model", default=None, metavar="F",
                   help="ONNX model in the ultralytics layout (default: the committed INT8 "
                        "stem detector models/stem_detector_int8.onnx)")
    p.add_argument("--json", action="store_true", help="print one JSON array (CONTRACT)")
    p.add_argument("--conf", type=float, default=0.25, metavar="S",
                   help="minimum score (default 0.25)")
    p.add_argument("--iou", type=float, default=0.5, metavar="T",
                   help="NMS IoU threshold (default 0.5)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="onnxruntime intra-op threads (default 1)")
    p.add_argument("--masks", type=Path, default=None, metavar="DIR",
                   help="write instance masks (segmentation models) as PNG files here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from PIL import Image

    from edge.perception.detector import DetectorConfig, OnnxDetector
    from edge.perception.quantize import decode_image

    if not 0.0 <= args.conf <= 1.0 or not 0.0 < args.iou <= 1.0 or args.threads < 1:
        raise InputError("--conf must be in [0, 1], --iou in (0, 1], --threads >= 1")
    det = OnnxDetector(args.model, DetectorConfig(score_threshold=args.conf,
                                                  iou_threshold=args.iou,
                                                  intra_threads=args.threads))
    if args.masks is not None:
        args.masks.mkdir(parents=True, exist_ok=True)
    results, failed = [], 0
    for name in args.images:
        path = Path(name)
        try:
            data = path.read_bytes()
        except OSError as exc:
            print(f"edge detect: {path}: cannot read ({exc.strerror or exc}); skipped",
                  file=sys.stderr)
            failed += 1
            continue
        try:
            image = decode_image(data, str(path))
        except InputError as exc:
            print(f"edge detect: {exc}; skipped", file=sys.stderr)
            failed += 1
            continue
        dets = det.detect(image)
        h, w = image.shape[:2]
        results.append({
            "image": name, "width": int(w), "height": int(h),
            "detections": [{"box": [round(v, 2) for v in d.box_xyxy],
                            "score": round(d.score, 4), "label": d.label} for d in dets],
        })
        if args.masks is not None:
            for k, d in enumerate(dets):
                if d.mask is not None:
                    Image.fromarray(d.mask.astype(np.uint8) * 255).save(
                        args.masks / f"{path.stem}_{k}.png")
        if not args.json:
            print(f"{name}: {w}x{h}, {len(dets)} stems")
            for d in dets:
                x1, y1, x2, y2 = d.box_xyxy
                print(f"  {d.label} {d.score:.3f} [{x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f}]")
    if args.json:
        print(json.dumps(results))
    return 2 if failed else 0
