"""The Zenoh participant of one unit: publishes its own summaries, takes in everyone's, answers
state queries and keeps the consensus (see edge.mesh.keys for the key space).

Threads: Zenoh's callback threads only decode and store (under one lock); one worker thread
flushes the rate-limited deltas and the periodic full refreshes, publishes the status, answers
join events (and peers whose status says they sent more than arrived, edge.mesh.resync)
with a state query and recomputes the consensus when the state changed. Wall-clock
times in the stats are UTC ns (``time.time_ns``); rate limits use the monotonic clock.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from edge.errors import InputError
from edge.fusion.estimate import TreeEstimate
from edge.mesh import keys
from edge.mesh.config import MeshConfig
from edge.mesh.consensus import Consensus, reconcile
from edge.mesh.resync import Resync, announced_digest
from edge.mesh.state import MeshState
from edge.mesh.wire import (
    KIND_DELTA,
    KIND_FULL,
    KIND_STATE,
    RECORD,
    encodable,
    encode,
    encode_trees,
    origin_crc,
    same_summary,
    tombstones,
)
from edge.outputs.inventory import InventoryRow, rows_from_trees

log = logging.getLogger(__name__)


def load_zenoh_config(path: str | Path, overrides: Sequence[tuple[str, str]] = ()) -> zenoh.Config:
    """A Zenoh config from a JSON5 file, with ``(key, json5 value)`` overrides; InputError naming
    the file when it cannot be read or parsed."""
    try:
        cfg = zenoh.Config.from_file(str(path))
        for k, v in overrides:
            cfg.insert_json5(k, v)
    except Exception as exc:  # zenoh raises ZError for syntax and unknown keys
        raise InputError(f"{path}: not a usable Zenoh config ({exc})") from exc
    return cfg


class MeshNode:
    """One unit in the mesh (API in the edge.mesh docstring).

    ``config_path``: a Zenoh JSON5 config (see deploy/zenoh/); ``site``/``unit``: key segments;
    ``origin``: the site origin (lat deg, lon deg, h m) every unit must share.
    """

    def __init__(
        self,
        config_path: str | Path,
        site: str,
        unit: str,
        origin: tuple[float, float, float],
        config: MeshConfig | None = None,
        overrides: Sequence[tuple[str, str]] = (),
    ) -> None:
        self.site = keys.check_segment("site", site)
        self.unit = keys.check_segment("unit", unit)
        self.origin = tuple(float(x) for x in origin)
        self.config = config or MeshConfig()
        self.crc = origin_crc(self.origin)  # type: ignore[arg-type]
        self.epoch_ns = time.time_ns()
        self.state = MeshState(self.config, self.crc)
        self._lock = threading.RLock()
        self._own: dict[int, np.void] = {}  # tree id -> latest own record (version set)
        self._pending: set[int] = set()
        self._base_ns: int | None = None
        self._seq = 0
        self._user_status: dict[str, Any] = {}
        self._consensus = Consensus([], [])
        self._consensus_generation = -1
        self._want_query = True
        self._peers: set[str] = set()
        self._peer_status: dict[str, dict[str, Any]] = {}
        self._stats: dict[str, int] = {
            "messages_sent": 0, "bytes_sent": 0, "records_sent": 0, "delta_messages": 0,
            "full_messages": 0, "messages_received": 0, "bytes_received": 0,
            "state_replies_sent": 0, "state_replies_received": 0, "queries_sent": 0,
            "skipped_own_trees": 0, "resync_queries": 0,
        }
        self._resync = Resync(2 * self.config.status_interval_s)
        self._times: dict[str, int] = {}
        # never yet (monotonic s): a box booted seconds ago publishes at once too
        self._last_full = self._last_flush = self._last_status = -math.inf
        self._stop = threading.Event()
        zcfg = load_zenoh_config(config_path, overrides)
        try:
            self.session = zenoh.open(zcfg)
        except Exception as exc:
            raise InputError(f"{config_path}: cannot open a Zenoh session ({exc})") from exc
        s = self.session
        self._pub = s.declare_publisher(keys.key(site, unit, "summary"))
        self._status_pub = s.declare_publisher(keys.key(site, unit, "status"))
        self._sub = s.declare_subscriber(keys.all_units(site, "summary"), self._on_summary)
        self._status_sub = s.declare_subscriber(keys.all_units(site, "status"), self._on_status)
        self._queryable = s.declare_queryable(keys.all_units(site, "state"), self._on_query)
        self._token = s.liveliness().declare_token(keys.key(site, unit, "alive"))
        self._alive_sub = s.liveliness().declare_subscriber(
            keys.all_units(site, "alive"), self._on_alive, history=True
        )
        self._worker = threading.Thread(target=self._run, name=f"mesh-{unit}", daemon=True)
        self._worker.start()

    # -- API --------------------------------------------------------------------------------------
    def publish(
        self,
        trees: Sequence[TreeEstimate],
        sys_pos: Sequence[float] | None = None,
        sys_dbh: Sequence[float] | None = None,
    ) -> int:
        """Offer the unit's current trees (all of them, site ENU); only those whose quantized
        summary changed are queued, trees no longer present become tombstones. Returns the
        number of trees queued. A non-finite tree is skipped and counted."""
        now_ns = time.time_ns()
        with self._lock:
            gp = [0.5] * len(trees) if sys_pos is None else [float(x) for x in sys_pos]
            gd = [0.5] * len(trees) if sys_dbh is None else [float(x) for x in sys_dbh]
            good = list(trees)
            if self._base_ns is None and good:
                self._base_ns = min(t.first_seen_ns for t in good)
            base = self._base_ns or 0
            try:
                recs = encode_trees(good, [0] * len(good), base, gp, gd)
            except ValueError:  # rare: find and skip the non-finite trees one by one
                keep = [i for i, t in enumerate(good) if encodable(t)]
                self._stats["skipped_own_trees"] += len(good) - len(keep)
                log.warning("mesh: skipped %d non-finite own trees", len(good) - len(keep))
                good = [good[i] for i in keep]
                recs = encode_trees(good, [0] * len(good), base, [gp[i] for i in keep],
                                    [gd[i] for i in keep])
            queued = 0
            present = set()
            for rec in recs:
                tree_id = int(rec["tree_id"])
                present.add(tree_id)
                old = self._own.get(tree_id)
                if old is not None and same_summary(old, rec):
                    continue
                rec["version"] = (int(old["version"]) if old is not None else 0) + 1
                self._own[tree_id] = rec
                self._pending.add(tree_id)
                queued += 1
            for tree_id, old in list(self._own.items()):
                if tree_id not in present and not int(old["flags"]) & 0x80:
                    self._own[tree_id] = tombstones([tree_id], [int(old["version"]) + 1])[0]
                    self._pending.add(tree_id)
                    queued += 1
            if queued:
                self._times["last_own_change_ns"] = now_ns
            return queued

    def publish_status(self, status: dict[str, Any], now: bool = False) -> None:
        """Merge ``status`` (JSON-able) into the unit's status message (sent every
        ``status_interval_s``, and at once when ``now``)."""
        with self._lock:
            self._user_status.update(status)
        if now:
            self._status()

    def peer_status(self) -> dict[str, dict[str, Any]]:
        """The latest status message of every peer alive now, by unit id."""
        with self._lock:
            return {u: dict(self._peer_status.get(u, {})) for u in sorted(self._peers)}

    def flush(self, full: bool = True) -> None:
        """``full``: send every own tree now (a full refresh, e.g. at the end of a run).
        Otherwise send the queued changes now if the rate limit allows (at most one delta per
        ``publish_interval_s``); if not, the worker sends them when it does."""
        now = time.monotonic()
        if not full and now - self._last_flush < self.config.publish_interval_s:
            return
        self._flush(now, force_full=full)

    def consensus(self) -> Consensus:
        """The consensus of the current state (recomputed when it changed)."""
        with self._lock:
            if self._consensus_generation != self.state.generation:
                snap = self.state.snapshot()
                gen = self.state.generation
                self._consensus = reconcile(snap, self.config)
                self._consensus_generation = gen
                self._times["last_consensus_ns"] = time.time_ns()
            return self._consensus

    def consensus_rows(self) -> list[InventoryRow]:
        """The consensus as inventory rows (consensus.csv)."""
        return rows_from_trees(self.consensus().trees, self.origin)

    def stats(self) -> dict[str, Any]:
        """Counters (bytes and messages sent/received, rejections by reason), times (UTC ns),
        peers alive, per-unit offsets and tree counts."""
        with self._lock:
            cons = self._consensus
            own = self.state.digest(self.unit)
            return {
                "unit": self.unit,
                "site": self.site,
                "epoch_ns": self.epoch_ns,
                **self._stats,
                "rejected": dict(sorted(self.state.rejected.items())),
                "times_ns": dict(sorted(self._times.items())),
                "peers_alive": sorted(self._peers),
                "units_held": {u: len(s.records) for u, s in sorted(self.state.units.items())},
                "consensus_trees": len(cons.trees),
                "offsets": [o.__dict__ for o in cons.offsets],
                "own_trees": sum(1 for r in self._own.values() if not int(r["flags"]) & 0x80),
                # what of its own trees this unit has sent (edge.mesh.resync)
                "digest": [self.epoch_ns, 0, 0] if own is None else [
                    own.epoch_ns, own.records, own.version_sum],
            }

    def close(self) -> None:
        """Stop the worker, undeclare everything, close the session (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._worker.join(timeout=5.0)
        for entity in (self._alive_sub, self._token, self._queryable, self._status_sub,
                       self._sub, self._status_pub, self._pub):
            try:
                entity.undeclare()
            except Exception:  # already gone with a broken session
                log.debug("undeclare failed", exc_info=True)
        self.session.close()

    def __enter__(self) -> MeshNode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Zenoh callbacks (decode and store only) -----------------------------------------------
    def _on_summary(self, sample: zenoh.Sample) -> None:
        unit = keys.unit_of(self.site, sample.key_expr, "summary")
        self._ingest(unit, sample.payload.to_bytes())

    def _ingest(self, unit: str | None, payload: bytes, rate_limit: bool = True) -> None:
        with self._lock:
            self._stats["messages_received"] += 1
            self._stats["bytes_received"] += len(payload)
            if unit is None:
                self.state._reject("bad_key", "?")
                return
            if unit == self.unit:
                return  # own data comes from publish(), never from the network
            if self.state.ingest_payload(unit, payload, time.monotonic(), rate_limit):
                self._times["last_remote_change_ns"] = time.time_ns()

    def _on_status(self, sample: zenoh.Sample) -> None:
        unit = keys.unit_of(self.site, sample.key_expr, "status")
        if unit is None or unit == self.unit:
            return
        payload = sample.payload.to_bytes()
        try:
            if len(payload) > 65536:
                raise ValueError("oversized")
            status = json.loads(payload)
            if not isinstance(status, dict):
                raise ValueError("not an object")
        except ValueError:
            with self._lock:
                self.state._reject("bad_status", unit)
            return
        with self._lock:
            self._peer_status[unit] = status
            announced = announced_digest(status)
            if announced is not None and self._resync.wants_query(
                    unit, announced, self.state.digest(unit), time.monotonic()):
                self._want_query = True  # it holds more than arrived here (edge.mesh.resync)
                self._stats["resync_queries"] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            for unit, payload in self.state_messages():
                query.reply(keys.key(self.site, unit, "state"), payload)
                with self._lock:
                    self._stats["state_replies_sent"] += 1
        except Exception:
            log.warning("mesh: answering a state query failed", exc_info=True)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        ok = reply.ok
        if ok is None:
            return
        unit = keys.unit_of(self.site, ok.key_expr, "state")
        with self._lock:
            self._stats["state_replies_received"] += 1
        # replies are answers to our own query: rate-limited like everything else
        self._ingest(unit, ok.payload.to_bytes())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        unit = keys.unit_of(self.site, sample.key_expr, "alive")
        if unit is None or unit == self.unit:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._peers.add(unit)
                self._want_query = True  # a unit (re)appeared: resynchronise
            else:
                self._peers.discard(unit)

    # -- worker -------------------------------------------------------------------------------
    def state_messages(self) -> list[tuple[str, bytes]]:
        """(unit, KIND_STATE message) for every unit held, own included, chunked."""
        out: list[tuple[str, bytes]] = []
        with self._lock:
            self._apply_own_pending()
            for unit in sorted(self.state.units):
                epoch, recs = self.state.unit_records(unit)
                by_base: dict[int, list[np.void]] = {}
                for rec, base in recs:
                    by_base.setdefault(base, []).append(rec)
                for base in sorted(by_base):
                    arr = np.array(by_base[base], dtype=RECORD)
                    for chunk in _chunks(arr, self.config.max_batch):
                        out.append((unit, encode(KIND_STATE, epoch, base, 0, self.crc, chunk)))
        return out

    def _apply_own_pending(self) -> None:
        """Put own records into the state through the codec (as a peer receives them)."""
        if not self._own:
            return
        arr = np.array([self._own[k] for k in sorted(self._own)], dtype=RECORD)
        for chunk in _chunks(arr, self.config.max_batch):
            payload = encode(KIND_FULL, self.epoch_ns, self._base_ns or 0, 0, self.crc, chunk)
            self.state.ingest_payload(self.unit, payload, time.monotonic(), rate_limit=False)

    def _flush(self, now: float, force_full: bool = False) -> None:
        with self._lock:
            full = force_full or (now - self._last_full >= self.config.full_refresh_s)
            ids = sorted(self._own) if full else sorted(self._pending)
            if not ids:
                if full:
                    self._last_full = now
                return
            arr = np.array([self._own[k] for k in ids], dtype=RECORD)
            kind = KIND_FULL if full else KIND_DELTA
            messages = []
            for chunk in _chunks(arr, self.config.max_batch):
                self._seq += 1
                messages.append(
                    (encode(kind, self.epoch_ns, self._base_ns or 0, self._seq, self.crc, chunk),
                     len(chunk))
                )
            self._apply_own_pending()
            self._pending.clear()
            if full:
                self._last_full = now
            self._last_flush = now
            self._times["last_flush_ns"] = time.time_ns()
        for payload, n in messages:
            self._pub.put(payload)
            with self._lock:
                self._stats["messages_sent"] += 1
                self._stats["bytes_sent"] += len(payload)
                self._stats["records_sent"] += n
                self._stats["full_messages" if full else "delta_messages"] += 1

    def _query_state(self) -> None:
        with self._lock:
            self._stats["queries_sent"] += 1
        self.session.get(keys.all_units(self.site, "state"), self._on_reply, timeout=5.0)

    def _status(self) -> None:
        with self._lock:
            status = {**self.stats(), **self._user_status}
        self._status_pub.put(json.dumps(status, sort_keys=True, default=str).encode("utf-8"))

    def _run(self) -> None:
        tick = min(0.05, self.config.publish_interval_s)
        while not self._stop.wait(tick):
            try:
                now = time.monotonic()
                if now - self._last_flush >= self.config.publish_interval_s:
                    self._flush(now)
                with self._lock:
                    want, self._want_query = self._want_query, False
                if want:
                    self._query_state()
                self.consensus()
                if now - self._last_status >= self.config.status_interval_s:
                    self._last_status = now
                    self._status()
            except Exception:
                log.exception("mesh worker step failed (continuing)")


def _chunks(arr: np.ndarray, size: int) -> list[np.ndarray]:
    return [arr[i : i + size] for i in range(0, len(arr), size)]
