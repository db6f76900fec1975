"""Export the trained stem detector to ONNX FP32 in the ultralytics detect layout.

Output ``output0``: 1 x 5 x N (cx, cy, w, h in input pixels, then the sigmoid ``stem`` score;
anchors P3, P4, P5 row-major: N = 8400 at ``--imgsz 640``, 2100 at 320); input ``images``
1 x 3 x imgsz x imgsz RGB 0..1 (the network is fully convolutional: any multiple of 32), or
1 x 3 x H x W with ``--dynamic`` (N follows: 5460 at 416 x 640).
Metadata as ultralytics writes it: names, imgsz, stride, task, batch, channels.
BatchNorm is folded into the convolutions before export.

Usage::

    python -m models.stem_detector.export --weights /tmp/detector_run/best.pt \
        --out models/stem_detector.onnx --imgsz 640
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

import torch
from torch import nn

from models.stem_detector.model import ExportModel, StemNet

IMGSZ = 640


def fuse(module: nn.Module) -> nn.Module:
    """Fold every Conv2d + BatchNorm2d pair of nn.Sequential blocks (eval mode)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for name, child in module.named_children():
        if isinstance(child, nn.Sequential):
            items = list(child)
            out: list[nn.Module] = []
            i = 0
            while i < len(items):
                a = items[i]
                if (isinstance(a, nn.Conv2d) and i + 1 < len(items)
                        and isinstance(items[i + 1], nn.BatchNorm2d)):
                    out.append(fuse_conv_bn_eval(a, items[i + 1]))
                    i += 2
                else:
                    out.append(fuse(a))
                    i += 1
            setattr(module, name, nn.Sequential(*out))
        else:
            fuse(child)
    return module


def metadata(imgsz: int = IMGSZ) -> dict[str, str]:
    return {
        "description": "edge stem detector (single class, trained on edge simulator frames)",
        "author": "edge",
        "date": dt.date.today().isoformat(),
        "version": "edge-stem-1",
        "license": "Apache-2.0",
        "docs": "models/README.md",
        "stride": "32",
        "task": "detect",
        "batch": "1",
        "imgsz": f"[{imgsz}, {imgsz}]",
        "names": "{0: 'stem'}",
        "channels": "3",
    }


def export(weights: Path, out: Path, imgsz: int = IMGSZ, dynamic: bool = False) -> None:
    """``dynamic``: input H and W (and N) are dynamic, as ``yolo export dynamic=True`` writes
    them; the runtime then letterboxes "rect" (padded to a multiple of 32 only), ``imgsz``
    being the largest side."""
    import onnx

    net = StemNet()
    net.load_state_dict(torch.load(weights, map_location="cpu"))
    net.eval()
    model = ExportModel(fuse(net), None if dynamic else imgsz).eval()
    x = torch.zeros(1, 3, imgsz, imgsz)
    axes = ({"images": {2: "height", 3: "width"}, "output0": {2: "anchors"}} if dynamic
            else None)
    torch.onnx.export(model, (x,), str(out), input_names=["images"], output_names=["output0"],
                      opset_version=17, dynamo=False, do_constant_folding=True,
                      dynamic_axes=axes)
    m = onnx.load(str(out))
    del m.metadata_props[:]
    for k, v in metadata(imgsz).items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    onnx.save(m, str(out))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="export the stem detector to ONNX")
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("models/stem_detector.onnx"))
    ap.add_argument("--imgsz", type=int, default=IMGSZ, help="square input size, px")
    ap.add_argument("--dynamic", action="store_true",
                    help="dynamic input H x W (rect letterbox at run time; imgsz = largest side)")
    args = ap.parse_args(argv)
    if args.imgsz % 32:
        ap.error("--imgsz must be a multiple of 32 (the largest stride)")
    export(args.weights, args.out, args.imgsz, args.dynamic)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
