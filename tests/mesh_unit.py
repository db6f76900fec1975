"""A mesh unit as a separate process for the fault tests: a real MeshNode (real Zenoh session)
fed with a unit's trees played step by step, as a tree map would offer them.

    python tests/mesh_unit.py --zenoh CFG --site S --unit U --out DIR
        [--view SEED:K] [--steps N] [--step-s S] [--linger S] [--full-refresh S]
        [--set KEY=JSON5]...

``--view SEED:K``: unit K's view of the synthetic forest SEED (tests/mesh_synth.py): the trees
in its band, its own GNSS offset and noise. Step i of N offers the first i/N of the trees, each
with n_obs growing (so trees change and go out again). Then it lingers, rewriting
DIR/consensus.csv whenever the consensus changes, until ``--linger`` s passed or DIR/stop
exists; DIR/published marks the end of its publishing, DIR/mesh.json gets the node's stats.
Prints "ready" once the session is open.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_synth import forest, unit_view

from edge.mesh.config import MeshConfig
from edge.mesh.node import MeshNode
from edge.outputs.inventory import format_inventory, write_text_atomic

ORIGIN = (61.8474, 24.2948, 180.0)
BANDS = ((-20.0, 5.0, 0.01), (-8.0, 15.0, 0.12), (4.0, 21.0, 0.12))


def view(seed: int, k: int):
    """Unit k's trees of forest ``seed`` (deterministic)."""
    truth = forest(np.random.default_rng(seed), 50)
    lo, hi, sigma_offset = BANDS[k]
    rng = np.random.default_rng([seed, k])
    seen = (truth[:, 1] > lo) & (truth[:, 1] < hi)
    return unit_view(rng, truth, seen, 0.03, sigma_offset, unit=f"u{k}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--zenoh", required=True)
    ap.add_argument("--site", default="testsite")
    ap.add_argument("--unit", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--view", default="7:0")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--step-s", type=float, default=0.2)
    ap.add_argument("--linger", type=float, default=30.0)
    ap.add_argument("--full-refresh", type=float, default=5.0)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = [tuple(s.split("=", 1)) for s in args.set]
    seed, k = (int(x) for x in args.view.split(":"))
    trees, sp, sd, _ = view(seed, k)
    cfg = MeshConfig(full_refresh_s=args.full_refresh, publish_interval_s=0.1)
    node = MeshNode(args.zenoh, args.site, args.unit, ORIGIN, cfg, overrides)
    print("ready", flush=True)
    n = len(trees)
    text: list[str | None] = [None]

    def write() -> None:
        new = format_inventory(node.consensus_rows())
        if new != text[0]:
            write_text_atomic(args.out / "consensus.csv", new)
            text[0] = new

    for step in range(1, args.steps + 1):
        m = int(np.ceil(step / args.steps * n))
        offered = [replace(t, n_obs=t.n_obs + step) for t in trees[:m]]
        node.publish(offered, sp[:m], sd[:m])
        time.sleep(args.step_s)
        write()
    node.publish([replace(t, n_obs=t.n_obs + args.steps) for t in trees], sp, sd)
    node.flush(full=True)
    (args.out / "published").touch()
    end = time.monotonic() + args.linger
    while time.monotonic() < end and not (args.out / "stop").exists():
        write()
        time.sleep(0.05)
    write_text_atomic(args.out / "mesh.json", json.dumps(node.stats(), default=str, indent=1))
    node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
