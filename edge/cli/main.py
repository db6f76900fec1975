"""The ``edge`` console script: argparse, one subcommand per module, errors to exit codes.

Exit status (CONTRACT): 0 success, 2 bad arguments or input (:class:`edge.errors.InputError`),
1 anything else. Error messages name the file, the place in it and what to do.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from edge import __version__
from edge.errors import EdgeError, InputError

#: subcommand modules under edge.cli, each with register(subparsers)
COMMANDS = (
    "demo",
    "simulate",
    "info",
    "importer",
    "export",
    "replay",
    "evaluate",
    "report",
    "bench",
    "detect",
    "model",
    "run",
)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or only the one ``argv`` names (its first word that is
    not an option): a command then imports only its own module, not every command's."""
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    names = (words[0],) if words and words[0] in COMMANDS else COMMANDS
    parser = argparse.ArgumentParser(
        prog="edge",
        description="Tree inventory with honest uncertainty from a forestry vehicle's sensors.",
    )
    parser.add_argument("--version", action="version", version=f"edge {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in names:
        importlib.import_module(f"edge.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except InputError as exc:
        print(f"edge {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except EdgeError as exc:
        print(f"edge {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
