"""The latest summary record per (unit, tree), as every unit holds it.

Idempotent and order independent: a record replaces the stored one only when its (epoch, version)
is newer; a newer epoch (the unit restarted) replaces everything the unit said before; a stale
epoch is ignored. Removed trees stay as tombstones so a late, older record cannot resurrect them.
Whatever arrives in whatever order, the same set of messages gives the same state.

Bad input never raises out of :meth:`MeshState.ingest_payload`: it is counted in ``rejected`` by
reason (see edge.mesh.wire for the decoder's reasons; here also ``flood``, ``bad_unit``,
``origin_mismatch``, ``stale_epoch``, ``too_many_trees``) and logged at most once per reason.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from edge.mesh.config import MeshConfig
from edge.mesh.wire import FLAG_REMOVED, RECORD, Batch, Limits, WireError, decode

log = logging.getLogger(__name__)
UNIT_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def limits_of(config: MeshConfig) -> Limits:
    return Limits(
        max_batch=config.max_batch,
        max_abs_coordinate_m=config.max_abs_coordinate_m,
        min_sigma_pos_m=config.min_sigma_pos_m,
        min_sigma_dbh_cm=config.min_sigma_dbh_cm,
        max_dbh_cm=config.max_dbh_cm,
    )


@dataclass
class _Bucket:
    """Token bucket: ``rate`` messages per second, ``burst`` at most."""

    rate: float
    burst: float
    tokens: float
    t_s: float

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + max(0.0, now_s - self.t_s) * self.rate)
        self.t_s = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class UnitState:
    """What one unit said: its epoch and the latest record (and its base_ns) per tree id;
    ``version_sum``: the sum of those records' versions (see ``MeshState.digest``)."""

    epoch_ns: int
    records: dict[int, tuple[np.void, int]] = field(default_factory=dict)
    version_sum: int = 0


@dataclass(frozen=True)
class Digest:
    """A unit's records in three numbers (``MeshState.digest``), sent in its status."""

    epoch_ns: int
    records: int
    version_sum: int

    def behind(self, held: Digest | None) -> bool:
        """Whether ``held`` (what another unit holds of this one) lacks part of it: an older
        epoch, fewer records or older versions. A holder ahead of this digest (a status older
        than the records it got since) is not behind."""
        if held is None or held.epoch_ns < self.epoch_ns:
            return self.records > 0
        return held.epoch_ns == self.epoch_ns and (held.records < self.records
                                                    or held.version_sum < self.version_sum)


@dataclass(frozen=True)
class Snapshot:
    """Every live (not removed) record, sorted by (unit, tree_id): ``units[i]`` is the unit of
    ``records[i]`` whose times are relative to ``base_ns[i]``."""

    units: tuple[str, ...]
    records: np.ndarray
    base_ns: np.ndarray


class MeshState:
    """The summaries of every unit (own included), fed with raw payloads."""

    def __init__(self, config: MeshConfig, origin_crc: int) -> None:
        self.config = config
        self.limits = limits_of(config)
        self.origin_crc = origin_crc
        self.units: dict[str, UnitState] = {}
        self.rejected: Counter[str] = Counter()
        self.accepted_records = 0
        self.generation = 0  # grows whenever the state changes
        self._buckets: dict[str, _Bucket] = {}
        self._logged: set[str] = set()

    def _reject(self, reason: str, unit: str, count: int = 1, detail: str = "") -> None:
        self.rejected[reason] += count
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("mesh: rejected input from %r: %s %s (counted from now on)",
                        unit[:64], reason, detail)

    def ingest_payload(self, unit: str, payload: bytes, now_s: float,
                       rate_limit: bool = True) -> bool:
        """Decode and apply one message from ``unit`` received at ``now_s`` (monotonic s);
        True when the state changed. Never raises for bad input."""
        if not UNIT_RE.match(unit):
            self._reject("bad_unit", unit)
            return False
        if rate_limit:
            bucket = self._buckets.get(unit)
            if bucket is None:
                burst = float(self.config.burst_messages)
                bucket = self._buckets[unit] = _Bucket(
                    self.config.max_messages_per_s, burst, burst, now_s
                )
            if not bucket.take(now_s):
                self._reject("flood", unit)
                return False
        try:
            batch = decode(payload, self.limits)
        except WireError as exc:
            self._reject(exc.reason, unit, detail=str(exc))
            return False
        for reason, n in sorted(batch.rejected.items()):
            self._reject(reason, unit, n)
        if batch.origin_crc != self.origin_crc:
            self._reject("origin_mismatch", unit,
                         detail="(set the same [site] origin on every unit)")
            return False
        return self.apply(unit, batch)

    def apply(self, unit: str, batch: Batch) -> bool:
        """Apply a decoded batch; True when something changed."""
        state = self.units.get(unit)
        if state is None or batch.epoch_ns > state.epoch_ns:
            if len(batch.records) == 0 and state is None:
                return False
            state = self.units[unit] = UnitState(batch.epoch_ns)
            changed = True
        elif batch.epoch_ns < state.epoch_ns:
            self._reject("stale_epoch", unit)
            return False
        else:
            changed = False
        cap = self.config.max_trees_per_unit
        for rec in batch.records:
            tree_id = int(rec["tree_id"])
            old = state.records.get(tree_id)
            had = 0 if old is None else int(old[0]["version"])
            if old is not None and had >= int(rec["version"]):
                continue
            if old is None and len(state.records) >= cap:
                self._reject("too_many_trees", unit)
                continue
            state.records[tree_id] = (rec.copy(), batch.base_ns)
            state.version_sum += int(rec["version"]) - had
            self.accepted_records += 1
            changed = True
        if changed:
            self.generation += 1
        return changed

    def digest(self, unit: str) -> Digest | None:
        """What is held of ``unit``: (epoch ns, records, sum of their versions), tombstones
        included; None when nothing is. A unit's versions only grow, so a holder that lacks a
        record or an update of that epoch has fewer records or a smaller sum than the unit's own
        digest (``behind``)."""
        state = self.units.get(unit)
        if state is None:
            return None
        return Digest(state.epoch_ns, len(state.records), state.version_sum)

    def unit_records(self, unit: str) -> tuple[int, list[tuple[np.void, int]]]:
        """(epoch, records sorted by tree id, tombstones included) of one unit."""
        state = self.units.get(unit)
        if state is None:
            return 0, []
        return state.epoch_ns, [state.records[k] for k in sorted(state.records)]

    def snapshot(self) -> Snapshot:
        """Every live record, sorted by (unit, tree_id)."""
        units: list[str] = []
        recs: list[np.void] = []
        bases: list[int] = []
        for unit in sorted(self.units):
            state = self.units[unit]
            for tree_id in sorted(state.records):
                rec, base = state.records[tree_id]
                if int(rec["flags"]) & FLAG_REMOVED:
                    continue
                units.append(unit)
                recs.append(rec)
                bases.append(base)
        arr = np.array(recs, dtype=RECORD) if recs else np.zeros(0, dtype=RECORD)
        return Snapshot(tuple(units), arr, np.asarray(bases, dtype=np.int64))
