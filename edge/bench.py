"""``edge bench``: this machine's performance figures, measured now (no figure is asserted).

- decode: packets/s of our Velodyne decoder and of velodyne_decoder on the same packets, at one
  rotation (75 packets) per call;
- fusion: seconds per tree-map update with 100 and with 10,000 trees in the map;
- replay: the real-time factor of the whole LiDAR-only pipeline over a simulated recording,
  measurement cost per observation, and the peak resident memory of the process.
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
    from edge.fusion.bench import run

    return run(sizes=(100, 10_000), repeats=2)


def bench_replay_figures(seconds: float = 20.0) -> dict[str, Any]:
    from edge.pipeline.run import run_replay
    from edge.sim.run import SimConfig, simulate

    with tempfile.TemporaryDirectory(prefix="edge-bench-") as tmp:
        sim = simulate(Path(tmp) / "sim", SimConfig(seed=3, seconds=seconds, camera=False))
        outcome = run_replay(sim.recording, Path(tmp) / "out", progress=False)
    report = outcome.report
    n_obs = report["counts"]["observations"]
    measure = report["timings_s"].get("measure", {}).get("total", 0.0)
    return {
        "data_s": report["data_s"],
        "wall_s": report["wall_s"],
        "realtime_factor_camera_off": report["realtime_factor"],
        "realtime_factor_camera_on": None,  # the camera path is not built yet
        "observations": n_obs,
        "measure_ms_per_observation": 1000 * measure / n_obs if n_obs else None,
        "stage_seconds": {k: v["total"] for k, v in report["timings_s"].items()},
    }


def run_all() -> dict[str, Any]:
    figures = {
        "machine": machine(),
        "decode": bench_decode_figures(),
        "fusion": bench_fusion_figures(),
        "replay": bench_replay_figures(),
        "detector": None,  # the stem detector is not built yet
    }
    figures["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return figures
