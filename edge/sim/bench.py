"""Benchmark of the simulator: prints how fast it runs against real time (never asserts).

    python -m edge.sim.bench [--seconds 60] [--camera on|off] [--fps 10] [--out DIR]

Prints the wall and CPU seconds of one ``simulate`` run, the real-time factor (simulated seconds
per wall or CPU second; above 1 is faster than real time) and the wall and CPU seconds spent per
stage (``camera`` includes ``camera_render``, rendering plus JPEG encoding, and
``camera_labels``, the label files). Run it with ``OMP_NUM_THREADS=1`` for the one-core figure
(OpenCV is set to one thread here).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from edge.sim.run import SimConfig, simulate


def benchmark(seconds: float = 60.0, *, camera: bool = True, fps: float = 10.0,
              labels: bool = True, out_dir: Path | None = None, seed: int = 0
              ) -> dict[str, object]:
    """Run one simulation and return its figures (seconds, messages, real-time factor)."""
    import cv2

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(out_dir) if out_dir is not None else Path(tmp)
        cpu0 = time.process_time()
        res = simulate(out, SimConfig(seed=seed, seconds=seconds, camera=camera, fps=fps,
                                      labels=camera and labels))
        cpu = time.process_time() - cpu0
        size = res.recording.stat().st_size
    return {
        "sim_seconds": seconds,
        "camera": camera,
        "fps": fps if camera else 0,
        "wall_s": round(res.wall_seconds, 2),
        "cpu_s": round(cpu, 2),
        "realtime_factor_wall": round(seconds / res.wall_seconds, 2),
        "realtime_factor_cpu": round(seconds / cpu, 2),
        "stage_wall_s": {k: round(v, 2) for k, v in res.stage_seconds.items()},
        "stage_cpu_s": {k: round(v, 2) for k, v in res.stage_cpu_seconds.items()},
        "messages": res.counts,
        "recording_mb": round(size / 1e6, 1),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--camera", choices=("on", "off"), default="on")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--labels", choices=("on", "off"), default="on")
    p.add_argument("--out", type=Path)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    figures = benchmark(a.seconds, camera=a.camera == "on", fps=a.fps,
                        labels=a.labels == "on", out_dir=a.out, seed=a.seed)
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
