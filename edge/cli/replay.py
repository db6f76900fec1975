"""``edge replay REC.mcap --out DIR``: the whole pipeline over a recording (CONTRACT)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from edge.outputs.compare import DEFAULT_TOLERANCE, compare_inventories
from edge.outputs.inventory import read_inventory
from edge.pipeline.config import load_config
from edge.rig import load_rig


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("replay", help="run the pipeline over a recording")
    p.add_argument("recording", type=Path, help="an MCAP recording (ours or rosbag2)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--rig", type=Path, help="rig.toml (default: the one embedded in the file)")
    p.add_argument("--config", type=Path, help="edge.toml (default: built-in defaults)")
    p.add_argument(
        "--camera",
        choices=("on", "off"),
        default=None,
        help="on: select stem points through the camera's stem detections where a frame exists "
        "(LiDAR-only elsewhere); off: LiDAR-only (default: the config's camera.enabled, false)",
    )
    p.add_argument("--unit", help="this unit's id in the inventory's units column")
    p.add_argument("--expect", type=Path, help="an accepted inventory.csv to compare against")
    p.add_argument(
        "--zenoh",
        type=Path,
        metavar="F",
        help="a Zenoh JSON5 config (see deploy/zenoh/): join the mesh, exchange tree summaries "
        "while replaying and for --linger s after, write DIR/consensus.csv",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=5.0,
        metavar="S",
        help="with --zenoh: after the replay, stay in the mesh until no peer is still "
        "replaying and nothing has changed for S seconds (default 5)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="start over even if --out holds the checkpoint of an interrupted run of the same "
        "recording and config (default: resume from it)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=DEFAULT_TOLERANCE,
        help=f"allowed change in sigmas before --expect fails (default {DEFAULT_TOLERANCE})",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edge.pipeline.run import run_replay

    expected = read_inventory(args.expect) if args.expect else None
    outcome = run_replay(
        args.recording,
        args.out,
        config=load_config(args.config),
        rig=load_rig(args.rig) if args.rig else None,
        unit=args.unit,
        camera=None if args.camera is None else args.camera == "on",
        fresh=args.fresh,
        zenoh=args.zenoh,
        linger_s=args.linger,
    )
    counts = outcome.report["counts"]
    print(
        f"{len(outcome.rows)} trees from {counts['observations']} observations "
        f"-> {args.out / 'inventory.csv'}"
    )
    if "mesh" in outcome.report:
        mesh = outcome.report["mesh"]
        print(
            f"{mesh['consensus_trees']} consensus trees from units "
            f"{', '.join(sorted(mesh['units_held']))} -> {args.out / 'consensus.csv'}"
        )
    if expected is None:
        return 0
    diff = compare_inventories(expected, outcome.rows, args.tolerance)
    print(diff.format(), file=sys.stderr if diff.regressed else sys.stdout)
    return 1 if diff.regressed else 0
