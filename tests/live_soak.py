"""A long live run for memory and latency over time (not a test: a measurement, run by hand).

The daemon (``edge run``) as a subprocess, the simulated rig (tests/live_rig.py) playing a
recording ``--loops`` times back to back (camera off), or once with ``--camera`` (the daemon
plays the recording's camera frames itself, ``[daemon.camera] source = "recording"``, and runs
the camera path); every ``--sample-s`` seconds the daemon's status.json is read. Writes
``OUT/soak.json``: the time series of RSS (MiB, the daemon's and its window worker's), PSS
(the two together, shared pages counted once), CPU and latency percentiles, and the final
status::

    python tests/live_soak.py /tmp/pool/fixed_s101/recording.mcap --loops 10 --out /tmp/soak
    python tests/live_soak.py /tmp/pool/cam_600/recording.mcap --loops 1 --camera --out /tmp/soak
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from live_rig import NS_PER_S, LiveRig, PtyPort, RigTargets, load_messages, play_looped
from live_rig import shift_to_start_at as shift_to

from edge.pipeline.run import rig_of


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path)
    p.add_argument("--loops", type=int, default=10)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--sample-s", type=float, default=10.0)
    p.add_argument("--record", action="store_true", help="keep the daemon's recorder on")
    p.add_argument("--camera", action="store_true",
                   help="the camera path on the recording's frames (one loop only)")
    args = p.parse_args(argv)
    if args.camera and args.loops != 1:
        p.error("--camera plays the recording once: use --loops 1")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "rig.toml").write_text(rig_of(args.recording).to_toml())
    messages = load_messages(args.recording)
    gnss, imu = PtyPort(), PtyPort()
    dp, pp = _free_port(), _free_port()
    shift = shift_to(messages, time.time_ns() + 15 * NS_PER_S)
    camera = (f'[daemon.camera]\nsource = "recording"\nrecording = "{args.recording}"\n'
              f"recording_delay_s = {shift // NS_PER_S}\n[camera]\nenabled = true\n"
              if args.camera else "")
    config = out / "edge.toml"
    config.write_text(f"""
[daemon]
rig = "{out / 'rig.toml'}"
output_dir = "{out / 'daemon'}"
resume = false
[daemon.lidar]
host = "127.0.0.1"
data_port = {dp}
position_port = {pp}
[daemon.gnss]
port = "{gnss.path}"
[daemon.imu]
port = "{imu.path}"
[daemon.recording]
enabled = {"true" if args.record else "false"}
[daemon.status]
period_s = {args.sample_s / 2}
{camera}""")
    log = (out / "daemon.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "run", "--config", str(config)],
                            stdout=log, stderr=subprocess.STDOUT)
    rig = LiveRig(RigTargets("127.0.0.1", dp, pp, gnss, imu), shift)
    series: list[dict] = []
    done = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        while not done.wait(args.sample_s):
            try:
                s = json.loads((out / "daemon" / "status.json").read_text())
            except (OSError, ValueError):
                continue
            lat = s["pipeline"].get("latency_ms", {}).get("sensor_to_map", {})
            series.append({"t_s": round(time.monotonic() - t0, 1), "rss_mib": s["rss_kib"] / 1024,
                           "children_rss_mib": s.get("children_rss_kib", 0) / 1024,
                           "pss_mib": s.get("pss_kib", 0) / 1024,
                           "peak_rss_mib": s["peak_rss_kib"] / 1024, "cpu_pct": s["cpu_percent"],
                           "tracks": s["pipeline"].get("tracks"), "p50_ms": lat.get("p50"),
                           "p99_ms": lat.get("p99"), "queue": s["queue_depth"]["pipeline"]})

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        schedule = play_looped(messages, rig, args.loops)
    finally:
        done.set()
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(300)
        rig.close()
    final = json.loads((out / "daemon" / "daemon.json").read_text())
    result = {"rc": rc, "loops": args.loops, "series": series, "schedule": schedule,
              "final": final}
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    rss = [s["rss_mib"] for s in series]
    pss = [s["pss_mib"] for s in series]
    print(json.dumps({"rc": rc, "rss_mib_first_last_max": [rss[0], rss[-1], max(rss)] if rss
                      else None, "peak_rss_mib": final.get("peak_rss_kib", 0) / 1024,
                      "pss_mib_first_last_max": [pss[0], pss[-1], max(pss)] if pss else None,
                      "latency": final["pipeline"]["latency_ms"]}, indent=2))
    return rc


if __name__ == "__main__":
    sys.exit(main())
