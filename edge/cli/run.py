"""``edge run --config F``: the live daemon on an edge box (CONTRACT; deploy/edge.service)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="the live daemon: sensors in, tree inventory out, until SIGTERM/SIGINT",
        description="Runs until SIGTERM or SIGINT, then flushes, persists the map and writes "
        "inventory.csv, inventory.geojson and report.json into daemon.output_dir.",
    )
    p.add_argument("--config", type=Path, required=True, help="edge.toml with a [daemon] section")
    p.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default="info",
        help="log level (default info; lines carry syslog priorities under journald)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edge.daemon.daemon import run_daemon
    from edge.daemon.logs import setup_logging
    from edge.pipeline.config import load_config

    setup_logging(getattr(logging, args.log_level.upper()))
    config = load_config(args.config)
    return run_daemon(config, str(args.config))
