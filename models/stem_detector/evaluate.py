"""Evaluate ONNX stem detectors: accuracy on held-out simulated frames and CPU latency.

Accuracy sets (both held out from training: other scene seeds, other styles):
- ``test``: the dataset's test split (15 scenes x 20 frames, letterboxed 320 x 320 cache);
- ``recording``: every ``--every``-th camera frame of a simulated recording with labels
  (``edge simulate --camera on``: 1280 x 800 JPEG frames, ``labels/coco.json``), run exactly as
  the pipeline runs them (decode, letterbox, ONNX, decode, NMS).
Metrics and the definition of a counted stem: ``models.stem_detector.metrics`` (boxes are
compared in "reference" pixels, ``metrics.REF_PX`` = 320 px across the letterbox, whatever the
model's and the cached data's input size, so the counting rule stays 16 x 64 px of a 1280-wide
frame). Latency: median
of ``--runs`` timed ``session.run`` calls on one model-sized input after a warm-up, per model and
thread count (no spinning): wall-clock median, 10th percentile and minimum, and the process CPU
time per call (on a loaded machine the CPU time of a 1-thread session is the compute it needed,
without the time spent waiting for a core); and the same for full ``detect()`` calls (letterbox,
inference, decoding, NMS) on a 1280 x 800 frame.

Usage::

    python -m models.stem_detector.evaluate models/stem_detector.onnx \
        models/stem_detector_int8.onnx --data /tmp/detector_data640 \
        --recording /tmp/pool/cam_s141 --out /tmp/detector_eval.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from edge.perception.detector import DetectorConfig, OnnxDetector
from models.stem_detector import metrics

#: score thresholds of the (recall, precision) sweep in the report
SWEEP = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)


def recording_set(folder: Path, every: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(BGR frame, gt boxes xyxy px) for every ``every``-th labelled frame of a recording."""
    from mcap_ros2.decoder import DecoderFactory

    from edge.perception.quantize import COMPRESSED_IMAGE, decode_image
    from edge.recording.reader import RecordingReader

    coco = json.loads((folder / "labels" / "coco.json").read_text())
    by_t = {im["t_ns"]: im["id"] for im in coco["images"]}
    boxes: dict[int, list[list[float]]] = {}
    for a in coco["annotations"]:
        x, y, w, h = a["bbox"]
        boxes.setdefault(a["image_id"], []).append([x, y, x + w, y + h])
    wanted = set(sorted(by_t)[::every])
    out = []
    factory = DecoderFactory()
    with RecordingReader(folder / "recording.mcap") as reader:
        reader.prelude()
        dec = None
        for channel, message in reader.messages():
            schema = reader.schema_of(channel)
            if schema is None or schema.name != COMPRESSED_IMAGE:
                continue
            dec = dec or factory.decoder_for(channel.message_encoding, schema)
            msg = dec(message.data)
            t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if t in wanted:
                img = decode_image(bytes(msg.data), f"frame {t}")
                gt = np.asarray(boxes.get(by_t[t], []), np.float64).reshape(-1, 4)
                out.append((img, gt))
    return out


def accuracy(det: OnnxDetector, frames, scale: float | None = None) -> dict[str, float]:
    """metrics.summary over (BGR image, gt xyxy) frames; boxes compared in input pixels."""
    rows = []
    for img, gt in frames:
        found = det.detect(img)
        s = scale if scale is not None else min(metrics.REF_PX / img.shape[1],
                                                metrics.REF_PX / img.shape[0])
        b = np.array([d.box_xyxy for d in found], np.float64).reshape(-1, 4) * s
        sc = np.array([d.score for d in found], np.float64)
        rows.append((b, sc, gt * s))
    out = metrics.summary(rows)
    out["wide_8px"] = metrics.summary(rows, min_w=8.0)
    out["by_height"] = metrics.by_height(rows)
    out["sweep"] = {f"{t:.2f}": metrics.recall_precision(rows, t) for t in SWEEP}
    return out


def latency(path: Path, threads: int, runs: int, frame: np.ndarray) -> dict[str, float]:
    det = OnnxDetector(path, DetectorConfig(intra_threads=threads, score_threshold=0.25))
    # the input the pipeline feeds for this frame (640 x 640, or 416 x 640 rect for a
    # dynamic-input model)
    shape = det.letterbox(frame)[0].shape
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    name = det.layout.input_name
    for _ in range(10):
        det.session.run(None, {name: x})
    ts, cpu = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        det.session.run(None, {name: x})
        ts.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    full, full_cpu = [], []
    for _ in range(max(5, runs // 4)):
        t, c = time.perf_counter(), time.process_time()
        det.detect(frame)
        full.append(time.perf_counter() - t)
        full_cpu.append(time.process_time() - c)
    return {"input_hw": list(shape[2:]),
            "session_ms_median": float(np.median(ts) * 1e3),
            "session_ms_p10": float(np.percentile(ts, 10) * 1e3),
            "session_ms_min": float(np.min(ts) * 1e3),
            "session_cpu_ms_median": float(np.median(cpu) * 1e3),
            "detect_1280x800_ms_median": float(np.median(full) * 1e3),
            "detect_1280x800_cpu_ms_median": float(np.median(full_cpu) * 1e3)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="evaluate ONNX stem detectors")
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--data", type=Path, default=Path("/tmp/detector_data"))
    ap.add_argument("--recording", type=Path, default=None,
                    help="simulated recording folder with labels/coco.json")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--no-latency", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    images = np.load(args.data / "test_images.npy", mmap_mode="r")
    rows = np.load(args.data / "test_boxes.npy")
    test_scale = metrics.REF_PX / images.shape[1]     # cached letterbox px -> reference px
    test = []
    for i in range(len(images)):
        gt = rows[rows[:, 0] == i, 1:5].astype(np.float64)
        test.append((np.ascontiguousarray(images[i][..., ::-1]), gt))
    rec = recording_set(args.recording, args.every) if args.recording else []
    report: dict[str, object] = {"load_avg": os.getloadavg(), "cpus": os.cpu_count()}
    for path in args.models:
        det = OnnxDetector(path, DetectorConfig(score_threshold=0.001, max_detections=100))
        entry: dict[str, object] = {"bytes": path.stat().st_size,
                                    "input_hw": list(det.layout.input_hw),
                                    "test": accuracy(det, test, scale=test_scale)}
        if rec:
            entry["recording"] = accuracy(det, rec)
        if not args.no_latency:
            frame = rec[0][0] if rec else np.zeros((800, 1280, 3), np.uint8)
            entry["latency"] = {t: latency(path, t, args.runs, frame) for t in (1, 2)}
        report[str(path)] = entry
        print(json.dumps({str(path): entry}), flush=True)
    report["load_avg_end"] = os.getloadavg()
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
