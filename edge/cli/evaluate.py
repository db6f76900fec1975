"""``edge evaluate INVENTORY.csv TRUTH.csv [--range M] [--gate M]``: one JSON object with recall,
precision, DBH MAE/RMSE/bias/R2, position RMSE, 95 % interval coverage and duplicates.

A malformed CSV raises :class:`edge.errors.InputError` naming the file and line (exit 2).
"""

from __future__ import annotations

import argparse
import json

from edge.errors import InputError
from edge.outputs.evaluate import DEFAULT_GATE_M, evaluate, read_truth
from edge.outputs.inventory import read_inventory


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="evaluate an inventory.csv against a truth.csv (prints one JSON object)"
    )
    p.add_argument("inventory", help="inventory.csv (CONTRACT columns)")
    p.add_argument("truth", help="truth.csv (tree_id, latitude, longitude, east_m, north_m, ...)")
    p.add_argument(
        "--range",
        type=float,
        default=None,
        metavar="M",
        help="only truth trees within M metres of the path (min_path_dist_m <= M)",
    )
    p.add_argument(
        "--gate",
        type=float,
        default=DEFAULT_GATE_M,
        metavar="M",
        help=f"largest distance (m) at which a reported tree matches a true one (default "
        f"{DEFAULT_GATE_M})",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.range is not None and args.range < 0:
        raise InputError(f"--range {args.range}: must be >= 0 metres")
    if args.gate <= 0:
        raise InputError(f"--gate {args.gate}: must be > 0 metres")
    inventory = read_inventory(args.inventory)
    truth = read_truth(args.truth)
    result = evaluate(inventory, truth, range_m=args.range, gate_m=args.gate)
    out = {"inventory": str(args.inventory), "truth": str(args.truth)} | result.to_dict()
    print(json.dumps(out, indent=2))
    return 0
