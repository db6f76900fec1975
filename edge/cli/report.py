"""``edge report DIR [--truth F]``: draw DIR/report.png from a replay's outputs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from edge.errors import InputError
from edge.outputs.evaluate import read_truth
from edge.outputs.inventory import read_inventory


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("report", help="draw report.png: map, DBH error, budget")
    p.add_argument("dir", type=Path, help="a replay's output folder")
    p.add_argument("--truth", type=Path, help="truth.csv to plot the DBH error against")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        from edge.outputs.plot import draw_report
    except ImportError as exc:
        raise InputError("edge report needs matplotlib: pip install 'edge[report]'") from exc
    try:
        report = json.loads((args.dir / "report.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{args.dir / 'report.json'}: cannot read ({exc})") from exc
    rows = read_inventory(args.dir / "inventory.csv")
    truth = read_truth(args.truth) if args.truth else None
    out = args.dir / "report.png"
    draw_report(out, rows, report, truth)
    print(f"-> {out}")
    return 0
