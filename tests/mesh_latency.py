"""Time from one unit's tree update to the consensus of the other units (README figure).

    python tests/mesh_latency.py [N]

Three MeshNodes (real Zenoh sessions, peer mode, TCP on 127.0.0.1) in this process; N times,
unit u0 changes one tree (n_obs + 1) through publish() and the clock runs until u1's and u2's
consensus show it. Prints JSON: median and max seconds, and the publish interval used.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_harness import free_ports, peer_config
from mesh_unit import ORIGIN, view

from edge.mesh.config import MeshConfig
from edge.mesh.node import MeshNode


def main(n: int = 20) -> dict:
    cfg = MeshConfig()
    with tempfile.TemporaryDirectory(prefix="mesh_latency_") as tmp:
        d = Path(tmp)
        p = free_ports(3)
        nodes = [MeshNode(peer_config(d / f"u{k}.json5", p[k], p[:k]), "lat", f"u{k}", ORIGIN,
                          cfg) for k in range(3)]
        views = [view(7, k) for k in range(3)]
        for node, (trees, sp, sd, _) in zip(nodes, views, strict=True):
            node.publish(trees, sp, sd)
        time.sleep(3.0)
        trees, sp, sd, _ = views[0]
        waits = []
        def n_obs_of_tree1(node: MeshNode) -> int:
            """n_obs of the consensus tree holding u0's tree 1 (u0's trees start 1 s apart)."""
            return next(r.n_obs for r in node.consensus_rows()
                        if "u0" in r.units and r.first_seen_ns <= trees[0].first_seen_ns)

        for i in range(1, n + 1):
            changed = [replace(t, n_obs=t.n_obs + i) if t.tree_id == 1 else t for t in trees]
            targets = [n_obs_of_tree1(node) + 1 for node in nodes[1:]]
            t0 = time.monotonic()
            nodes[0].publish(changed, sp, sd)
            while any(n_obs_of_tree1(node) < target
                      for node, target in zip(nodes[1:], targets, strict=True)):
                time.sleep(0.002)
            waits.append(time.monotonic() - t0)
            time.sleep(0.3 + 0.1 * (i % 3))
        for node in nodes:
            node.close()
    w = np.array(waits)
    return {"updates": n, "median_s": float(np.median(w)), "max_s": float(w.max()),
            "publish_interval_s": cfg.publish_interval_s}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]) if len(sys.argv) > 1 else 20), indent=1))
