"""``edge bench [--json]``: the performance figures of this machine."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="measure this machine's performance figures")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _print(values: dict, depth: int) -> None:
    for key, value in values.items():
        if isinstance(value, dict):
            print(f"{'  ' * depth}{key}:")
            _print(value, depth + 1)
        else:
            print(f"{'  ' * depth}{key}: {_fmt(value)}")


def run(args: argparse.Namespace) -> int:
    from edge.bench import run_all

    figures = run_all()
    if args.json:
        print(json.dumps(figures, indent=1))
        return 0
    _print(figures, 0)
    return 0
