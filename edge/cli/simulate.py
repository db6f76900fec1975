"""``edge simulate``: a synthetic forest drive as a recording plus its ground truth.

Writes DIR/recording.mcap (raw VLP-16 packets, NMEA, Xbus, JPEG frames, as if recorded live),
DIR/truth.csv, DIR/rig.toml and, with the camera on, DIR/labels/. The same seed gives the same
forest for every ``--lane``; each lane's sensor noise is independent.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edge.errors import InputError


def _on_off(value: str) -> bool:
    if value not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {value!r}")
    return value == "on"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand."""
    from edge.sim.gnss import GNSS_MODES
    from edge.sim.scene import DEFAULT_N_TREES

    p = subparsers.add_parser(
        "simulate",
        help="simulate a forest drive: DIR/recording.mcap, truth.csv, rig.toml (, labels/)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="forest and noise seed (default 0)")
    p.add_argument("--seconds", type=float, default=60.0, help="duration of the drive (s)")
    p.add_argument("--trees", type=int, default=DEFAULT_N_TREES,
                   help=f"trees in the 60 x 40 m plot (default {DEFAULT_N_TREES})")
    p.add_argument("--lane", type=int, default=0,
                   help="lane (strip road) to drive: 0 .. lanes-1")
    p.add_argument("--lanes", type=int, default=2,
                   help="strip roads in the plot (default 2; the forest depends on it, so give "
                        "every unit of one plot the same value)")
    p.add_argument("--gnss", choices=sorted(GNSS_MODES), default="rtk-fixed",
                   help="GNSS fix type and error model (default rtk-fixed)")
    p.add_argument("--gnss-claims", choices=sorted(GNSS_MODES), metavar="MODE",
                   help="the fix type the NMEA states (GGA quality, GST sigma) where it is not "
                        "--gnss's: e.g. --gnss rtk-float --gnss-claims rtk-fixed, a receiver "
                        "that says fixed while it drifts (default: --gnss)")
    p.add_argument("--gnss-hz", type=float, default=10.0, metavar="HZ",
                   help="GNSS fixes per second (default 10; 0.5-20)")
    p.add_argument("--camera", type=_on_off, default=True, metavar="on|off",
                   help="render camera frames (default on)")
    p.add_argument("--fps", type=float, default=10.0, help="camera frame rate (default 10)")
    p.add_argument("--labels", type=_on_off, default=True, metavar="on|off",
                   help="write per-frame stem labels to DIR/labels/ (default on)")
    p.add_argument("--images", action="store_true",
                   help="also write the frames as DIR/images/<t_ns>.jpg (for training)")
    p.add_argument("--return-mode", choices=("strongest", "last", "dual"), default="strongest",
                   help="VLP-16 return mode (default strongest)")
    p.add_argument("--rpm", type=float, default=600.0, help="VLP-16 rotation rate (300-1200)")
    p.add_argument("--rig", type=Path, metavar="F",
                   help="rig.toml to simulate instead of the default")
    p.add_argument("--start", metavar="ISO8601",
                   help="UTC start time (default 2026-06-01T09:00:00Z)")
    p.add_argument("--heading-bias-deg", type=float, help="fixed HDT heading bias (default drawn)")
    p.add_argument("--max-lean-deg", type=float, default=5.0,
                   help="largest stem lean from the vertical (default 5; half-normal, sd max/2.5)")
    p.add_argument("--calibration-error", action="store_true",
                   help="mount the LiDAR off its rig.toml pose by an error drawn from the rig's "
                        "sigma_xyz_m / sigma_rpy_deg (the written rig.toml stays nominal)")
    p.add_argument("--no-stops", action="store_true", help="drive without stopping")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _start_ns(text: str | None) -> int:
    import datetime as dt

    from edge.sim.run import DEFAULT_START_NS

    if text is None:
        return DEFAULT_START_NS
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as exc:
        raise InputError(f"--start {text!r} is not an ISO 8601 time: {exc}") from exc
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return int(t.timestamp()) * 1_000_000_000 + t.microsecond * 1000


def run(args: argparse.Namespace) -> int:
    """Run the simulation; prints a short summary. Raises InputError for bad arguments."""
    from edge.sim.run import SimConfig, simulate

    rig_text = None
    if args.rig is not None:
        try:
            rig_text = args.rig.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"--rig {args.rig}: cannot read it ({exc.strerror})") from exc
    cfg = SimConfig(
        seed=args.seed,
        seconds=args.seconds,
        n_trees=args.trees,
        lane=args.lane,
        n_lanes=args.lanes,
        gnss_mode=args.gnss,
        gnss_claims=args.gnss_claims,
        gnss_hz=args.gnss_hz,
        camera=args.camera,
        fps=args.fps,
        labels=args.labels,
        save_images=args.images,
        start_ns=_start_ns(args.start),
        rig_toml=rig_text,
        rig_source=str(args.rig) if args.rig is not None else "rig.toml",
        heading_bias_deg=args.heading_bias_deg,
        max_lean_deg=args.max_lean_deg,
        calibration_error=args.calibration_error,
        stops=not args.no_stops,
        return_mode=args.return_mode,
        rpm=args.rpm,
        progress=not (args.quiet or args.json) and sys.stderr.isatty(),
    )
    res = simulate(args.out, cfg)
    summary = {
        "recording": str(res.recording),
        "truth": str(res.truth_csv),
        "rig": str(res.rig_toml),
        "labels": str(res.labels_dir) if res.labels_dir else None,
        "trees": res.n_trees,
        "messages": res.counts,
        "sim_seconds": res.sim_seconds,
        "wall_seconds": round(res.wall_seconds, 2),
        "stage_seconds": {k: round(v, 2) for k, v in res.stage_seconds.items()},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items()))
        print(f"wrote {res.recording} ({res.sim_seconds:g} s simulated in "
              f"{res.wall_seconds:.1f} s: {counts})")
        print(f"wrote {res.truth_csv} ({res.n_trees} trees) and {res.rig_toml}")
        if res.labels_dir:
            print(f"wrote labels to {res.labels_dir}")
    return 0
