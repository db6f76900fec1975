"""A malicious / broken mesh peer (separate process, real Zenoh session): for ``--seconds`` it
publishes NaN blobs, zero and tiny variances, absurd coordinates and DBH, unknown versions,
truncated and oversized batches, random bytes, a flood of valid-looking messages from a
foreign origin, and answers state queries with garbage.

    python tests/mesh_garbage.py --zenoh CFG --site S --unit evil --seconds 4 --out DIR
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_unit import ORIGIN, view

from edge.mesh import wire


def payloads(rng: np.random.Generator) -> list[bytes]:
    trees, sp, sd, _ = view(7, 1)
    crc = wire.origin_crc(ORIGIN)
    base = trees[0].first_seen_ns
    good = wire.encode_trees(trees, [10**6] * len(trees), base, sp, sd)
    out = [np.full(64, np.nan).tobytes(), rng.bytes(30 + 39 * 3), b"", b"EM"]
    for field, value in (("sigma_e", 0), ("sigma_dbh", 0), ("sigma_n", 2), ("east_mm", 2**31 - 1),
                         ("north_mm", -(2**31)), ("dbh", 0), ("dbh", 65535), ("n_obs", 0),
                         ("rho", -32768), ("sys_pos", 255)):
        rec = good.copy()
        rec[field] = value
        out.append(wire.encode(0, time.time_ns(), base, 1, crc, rec))
    msg = wire.encode(0, time.time_ns(), base, 1, crc, good)
    out.append(msg[:2] + bytes([2]) + msg[3:])  # unknown wire version
    out.append(msg[:-10])  # truncated
    out.append(struct.pack("<2sBBqqIHI", b"EM", 1, 0, 1, base, 1, 65535, crc))  # oversized
    out.append(wire.encode(0, time.time_ns(), base, 1, crc ^ 0xFFFF, good))  # foreign origin
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--zenoh", required=True)
    ap.add_argument("--site", default="testsite")
    ap.add_argument("--unit", default="evil")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--view", help="ignored (the harness passes it to every unit)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    session = zenoh.open(zenoh.Config.from_file(args.zenoh))
    bad = payloads(rng)

    def on_query(query: zenoh.Query) -> None:
        for p in bad:
            query.reply(f"forest/{args.site}/{args.unit}/state", p)

    queryable = session.declare_queryable(f"forest/{args.site}/*/state", on_query)
    own = session.declare_publisher(f"forest/{args.site}/{args.unit}/summary")
    odd = session.declare_publisher(f"forest/{args.site}/bad%unit/summary")
    token = session.liveliness().declare_token(f"forest/{args.site}/{args.unit}/alive")
    print("ready", flush=True)
    sent = 0
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for p in bad:
            own.put(p)
            sent += 1
        for _ in range(200):  # flood
            own.put(bad[-1])
            sent += 1
        odd.put(bad[5])
        time.sleep(0.01)
    (args.out / "garbage.json").write_text(json.dumps({"sent": sent}))
    token.undeclare()
    queryable.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
