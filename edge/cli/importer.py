"""``edge import --out REC.mcap [--pcap F] [--nmea F] [--xsens F] [--images DIR] [--rig F]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from edge.recording.importer import import_logs
from edge.rig import load_rig


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("import", help="raw logs (pcap, NMEA, Xbus, images) to a recording")
    p.add_argument("--out", type=Path, required=True, help="the recording to write (.mcap)")
    p.add_argument("--pcap", type=Path, help="Velodyne capture: pcap or pcapng")
    p.add_argument("--nmea", type=Path, help="NMEA 0183 text log")
    p.add_argument("--xsens", type=Path, help="raw Xbus byte stream (MTData2)")
    p.add_argument("--images", type=Path, help="folder of <t_ns>.jpg / <t_ns>.png frames")
    p.add_argument("--rig", type=Path, help="rig.toml, embedded in the recording")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig) if args.rig else None
    summary = import_logs(
        args.out,
        pcap_path=args.pcap,
        nmea_path=args.nmea,
        xsens_path=args.xsens,
        images_dir=args.images,
        rig=rig,
        rig_toml=args.rig.read_text() if args.rig else None,
    )
    for source, n in summary.messages.items():
        skipped = summary.skipped.get(source) or {}
        note = ", ".join(f"{k} {v}" for k, v in sorted(skipped.items()))
        print(f"{source}: {n} messages" + (f" (skipped: {note})" if note else ""))
    print(f"-> {args.out}")
    return 0
