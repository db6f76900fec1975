"""``edge info REC.mcap``: channels, message counts, time span and rig of a recording."""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime

from edge.recording.summary import RecordingInfo, inspect


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("info", help="describe a recording (ours or a foreign MCAP)")
    p.add_argument("recording", help="an MCAP file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def iso(ns: int | None) -> str:
    if ns is None:
        return "-"
    stamp = datetime.fromtimestamp(ns // 1_000_000_000, tz=UTC)
    return stamp.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns % 1_000_000_000:09d}Z"


def as_dict(info: RecordingInfo) -> dict:
    return {
        "file": str(info.path),
        "bytes": info.size,
        "library": info.library,
        "profile": info.profile,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "messages": info.messages,
        "channels": [c.__dict__ for c in info.channels],
        "attachments": info.attachments,
        "metadata": info.metadata,
        "rig": info.rig_toml,
        "damage": [d.__dict__ for d in info.damage],
    }


def run(args: argparse.Namespace) -> int:
    info = inspect(args.recording)
    if args.json:
        print(json.dumps(as_dict(info), indent=1))
        return 0
    span = "-"
    if info.start_ns is not None and info.end_ns is not None:
        span = f"{(info.end_ns - info.start_ns) / 1e9:.3f} s"
    print(f"file:      {info.path} ({info.size} bytes)")
    print(f"written:   {info.library or '-'} (profile {info.profile or '-'})")
    print(f"time:      {iso(info.start_ns)} .. {iso(info.end_ns)} ({span})")
    print(f"messages:  {info.messages}")
    width = max([len(c.topic) for c in info.channels] + [5])
    swidth = max([len(c.schema) for c in info.channels] + [4])
    print("channels:")
    for c in info.channels:
        print(f"  {c.topic:<{width}}  {c.schema:<{swidth}}  {c.encoding:<5} {c.messages:>9}")
    for name, size in info.attachments.items():
        print(f"attachment: {name} ({size} bytes)")
    for d in info.damage:
        print(f"DAMAGED:   {d.describe(info.path)}")
    if info.rig_toml:
        print("rig:")
        for line in info.rig_toml.strip().splitlines():
            print(f"  {line}")
    return 0
