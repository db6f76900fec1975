"""The mesh during ``edge replay --zenoh``: publish the tree map while the replay runs, linger,
write DIR/consensus.csv (CONTRACT columns), DIR/mesh.json (counters, offsets, timings) and
DIR/summaries.bin (the consensus inputs verbatim, so it can be recomputed offline).

The replay wires it as ``mesh = ReplayMesh.start(...)``, ``replay(rec, mesh.wrap(sink, pipeline))``
and ``mesh.finish(pipeline, out_dir)``; nothing here knows files other than those two outputs.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from pathlib import Path
from typing import Any

from drivers.messages import RawMessage, RawSink
from edge.errors import InputError
from edge.fusion.treemap import TreeMap
from edge.mesh.config import MeshConfig
from edge.mesh.evidence import own_evidence
from edge.mesh.node import MeshNode
from edge.outputs.inventory import format_inventory, write_text_atomic

log = logging.getLogger(__name__)
MAX_LINGER_S = 3600.0  # a peer stuck in "replaying" does not keep a replay for ever


def write_summaries(path: Path, messages: list[tuple[str, bytes]]) -> None:
    """The inputs of the consensus, verbatim: per message u16 unit length, the unit id (UTF-8),
    u32 payload length, the wire payload (little endian). See :func:`read_summaries`."""
    parts = []
    for unit, payload in messages:
        u = unit.encode("utf-8")
        parts += [struct.pack("<H", len(u)), u, struct.pack("<I", len(payload)), payload]
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(b"".join(parts))
    tmp.replace(path)


def read_summaries(path: str | Path) -> list[tuple[str, bytes]]:
    """(unit, payload) messages of a summaries.bin; InputError when it is cut short."""
    data = Path(path).read_bytes()
    out, i = [], 0
    while i < len(data):
        try:
            (n,) = struct.unpack_from("<H", data, i)
            unit = data[i + 2 : i + 2 + n].decode("utf-8")
            (m,) = struct.unpack_from("<I", data, i + 2 + n)
        except (struct.error, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: damaged at byte {i} ({exc})") from exc
        start = i + 6 + n
        if start + m > len(data):
            raise InputError(f"{path}: cut short at byte {i}")
        out.append((unit, data[start : start + m]))
        i = start + m
    return out


class _HasTreeMap:
    tree_map: TreeMap


class PublishingSink:
    """A RawSink that passes every message on and offers the tree map to the node at most every
    ``interval_s`` of wall time (checked every 64 messages)."""

    def __init__(self, inner: RawSink, pipeline: _HasTreeMap, node: MeshNode,
                 interval_s: float) -> None:
        self.inner, self.pipeline, self.node, self.interval_s = inner, pipeline, node, interval_s
        self._n = 0
        self._last = time.monotonic()

    def push(self, msg: RawMessage) -> None:
        self.inner.push(msg)
        self._n += 1
        if self._n % 64 == 0 and time.monotonic() - self._last >= self.interval_s:
            self._last = time.monotonic()
            self.offer()

    def offer(self) -> None:
        ev = own_evidence(self.pipeline.tree_map)
        self.node.publish(ev.trees, ev.sys_pos, ev.sys_dbh)

    def __getattr__(self, name: str) -> Any:  # finish() and the like go to the inner sink
        return getattr(self.inner, name)


class ReplayMesh:
    """A node for one replay (see the module docstring)."""

    def __init__(self, node: MeshNode, linger_s: float) -> None:
        self.node = node
        self.linger_s = linger_s

    @classmethod
    def start(
        cls,
        zenoh_config: str | Path,
        *,
        site: str,
        unit: str,
        origin: tuple[float, float, float] | None,
        config: MeshConfig,
        linger_s: float,
    ) -> ReplayMesh:
        """Join the mesh. InputError without a configured site origin (every unit must share
        one frame) or a negative linger."""
        if origin is None:
            raise InputError(
                "--zenoh: every unit of a mesh must share one site frame: set [site] origin = "
                "[lat, lon, h] (the same on every unit) in the --config file"
            )
        if linger_s < 0:
            raise InputError(f"--linger {linger_s}: must be >= 0 seconds")
        node = MeshNode(zenoh_config, site, unit, origin, config)
        node.publish_status({"phase": "replaying"}, now=True)
        return cls(node, linger_s)

    def wrap(self, sink: RawSink, pipeline: _HasTreeMap) -> PublishingSink:
        return PublishingSink(sink, pipeline, self.node, self.node.config.publish_interval_s)

    def finish(self, pipeline: _HasTreeMap, out_dir: str | Path) -> dict[str, Any]:
        """Publish the final map and linger until no alive peer says it is still replaying and
        the mesh state has not changed for ``linger_s`` (at most ``MAX_LINGER_S``), rewriting
        consensus.csv whenever it changes; then write mesh.json and summaries.bin and leave the
        mesh. Returns the stats."""
        out = Path(out_dir)
        node = self.node
        try:
            ev = own_evidence(pipeline.tree_map)
            node.publish(ev.trees, ev.sys_pos, ev.sys_dbh)
            node.flush(full=True)
            node.publish_status({"phase": "lingering"}, now=True)
            done_ns = time.time_ns()
            start = time.monotonic()
            quiet_since = start
            text = None
            generation = -1
            while True:
                now = time.monotonic()
                if node.state.generation != generation:  # peers still change: linger on
                    generation = node.state.generation
                    quiet_since = now
                new = format_inventory(node.consensus_rows())
                if new != text:
                    write_text_atomic(out / "consensus.csv", new)
                    text = new
                replaying = [u for u, st in node.peer_status().items()
                             if st.get("phase") == "replaying"]
                if replaying:  # wait for the peers still replaying (while they are alive)
                    quiet_since = now
                if now - quiet_since >= self.linger_s or now - start >= MAX_LINGER_S:
                    break
                time.sleep(0.1)
            write_summaries(out / "summaries.bin", node.state_messages())
            stats = node.stats()
            stats["replay_done_ns"] = done_ns
            write_text_atomic(out / "mesh.json", json.dumps(stats, indent=2, sort_keys=True,
                                                            default=str) + "\n")
            return stats
        finally:
            node.close()

    def close(self) -> None:
        self.node.close()
