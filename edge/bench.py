"""``edge bench``: this machine's performance figures, measured now (no figure is asserted).

- decode: packets/s of our Velodyne decoder and of velodyne_decoder on the same packets, at one
  rotation (75 packets) per call;
- fusion: seconds per tree-map update with 100 and with 10,000 trees in the map, and the map's
  memory as bytes per tree plus bytes per observation;
- detector: the committed stem detector, FP32 and INT8, at 1 and 2 threads: median latency of
  one inference on the input a 1280x800 frame gets (640x416 for the dynamic-input model) and of
  a whole ``detect`` on that frame (letterbox, decoding, NMS);
- replay: the real-time factor of the whole pipeline over a simulated recording with the camera
  path off and on, and the measurement and fusion cost per tree of the inventory (and the
  measurement's per observation);
- peak_rss_mb: the peak resident memory of this process over all of the above (the replays'
  window workers and the simulator of the bench drive run in child processes).
"""

from __future__ import annotations

import platform
import resource
import tempfile
from pathlib import Path
from typing import Any


def machine() -> dict[str, Any]:
    import os

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }


def bench_decode_figures() -> dict[str, Any]:
    from drivers.velodyne.bench import ROTATION_PACKETS, bench_decode

    result = bench_decode(15000, batch_sizes=(ROTATION_PACKETS,))
    ours = result["ours_pps"][ROTATION_PACKETS]
    theirs = (result["velodyne_decoder_pps"] or {}).get(ROTATION_PACKETS)
    return {
        "packets_per_s": ours,
        "velodyne_decoder_packets_per_s": theirs,
        "ratio_to_velodyne_decoder": ours / theirs if theirs else None,
        "velodyne_decoder_version": result["velodyne_decoder_version"],
    }


def bench_fusion_figures() -> dict[str, Any]:
    from edge.fusion.bench import memory_per_tree, run

    return run(sizes=(100, 10_000), repeats=2) | memory_per_tree()


def _median_ms(fn, runs: int) -> float:
    import time

    import numpy as np

    fn()  # warm-up
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def bench_detector_figures(runs: int = 50) -> dict[str, Any] | None:
    """Per model file and thread count: ``infer_ms`` (the ONNX session on one letterboxed input)
    and ``detect_ms`` (letterbox, inference, decoding and NMS of a 1280x800 frame)."""
    import numpy as np

    from edge.perception.detector import MODELS_DIR, DetectorConfig, OnnxDetector

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (800, 1280, 3), dtype=np.uint8)
    out: dict[str, Any] = {}
    for name in ("stem_detector.onnx", "stem_detector_int8.onnx"):
        path = MODELS_DIR / name
        if not path.is_file():
            continue
        for threads in (1, 2):
            det = OnnxDetector(path, DetectorConfig(intra_threads=threads))
            x, _ = det.letterbox(frame)
            feed = {det.layout.input_name: x.astype(det.layout.input_dtype)}
            out[f"{name}@{threads}t"] = {
                "input_hw": list(x.shape[2:]),
                "infer_ms": _median_ms(lambda d=det, f=feed: d.session.run(None, f), runs),
                "detect_ms": _median_ms(lambda d=det: d.detect(frame), runs // 2),
            }
    return out or None


def _replay_figures(recording: Path, out: Path, camera: bool) -> dict[str, Any]:
    import time

    from edge.pipeline.run import run_replay

    def children_cpu_s() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    cpu0, child0 = time.process_time(), children_cpu_s()
    report = run_replay(recording, out, camera=camera, progress=False, fresh=True).report
    n_obs, n_trees = report["counts"]["observations"], report["counts"]["trees_confirmed"]
    seconds = {k: v["total"] for k, v in report["timings_s"].items()}

    def ms_per(stage: str, n: int) -> float | None:
        return 1000 * seconds.get(stage, 0.0) / n if n else None

    return {
        "wall_s": report["wall_s"],
        "realtime_factor": report["realtime_factor"],
        # CPU seconds of this process and of the measurement workers (less load-sensitive than
        # the wall time where other work shares the cores)
        "cpu_s_main": time.process_time() - cpu0,
        "cpu_s_workers": children_cpu_s() - child0,
        "observations": n_obs,
        "trees": n_trees,
        # a tree's cost over the drive: the breast-height measurement of all its readings (the
        # candidates that were rejected included), and their fusion into the map
        "measure_ms_per_observation": ms_per("measure", n_obs),
        "measure_ms_per_tree": ms_per("measure", n_trees),
        "fusion_ms_per_tree": ms_per("fusion", n_trees),
        "stage_seconds": seconds,
    }


#: the bench drive, simulated in a child process so that the simulator's memory (its camera
#: renderer) stays out of this process's peak RSS
_SIMULATE = ("import sys; from pathlib import Path; from edge.sim.run import SimConfig, simulate; "
             "simulate(Path(sys.argv[1]), SimConfig(seed=3, seconds=float(sys.argv[2]), "
             "labels=False))")


def bench_replay_figures(seconds: float = 20.0) -> dict[str, Any]:
    """One simulated drive (camera on, 10 fps) replayed with the camera path off and on."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory(prefix="edge-bench-") as tmp:
        sim = Path(tmp) / "sim"
        subprocess.run([sys.executable, "-c", _SIMULATE, str(sim), str(seconds)], check=True)
        recording = sim / "recording.mcap"
        figures: dict[str, Any] = {"data_s": seconds}
        figures["camera_off"] = _replay_figures(recording, Path(tmp) / "off", False)
        figures["camera_on"] = _replay_figures(recording, Path(tmp) / "on", True)
    return figures


def run_all() -> dict[str, Any]:
    figures = {
        "machine": machine(),
        "decode": bench_decode_figures(),
        "fusion": bench_fusion_figures(),
        "detector": bench_detector_figures(),
        "replay": bench_replay_figures(),
    }
    figures["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return figures
