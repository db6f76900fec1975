"""The tree map on disk: SQLite in WAL mode, one transaction per update batch.

A process killed with SIGKILL loses at most the batch it was applying: every :meth:`TreeStore.save`
commits the batch's changed and removed tracks and the map's counters (``next_id``, ``batches``,
``clock_ns``) in one transaction, so the file always holds the state after some whole batch. A
restart :meth:`TreeStore.load`s it and feeds the batches after ``TreeMap.batches`` again (or
resumes after the caller's own ``cursor`` token, committed with the batch): the map goes on exactly
as an uninterrupted run (floats are stored as IEEE doubles, bit for bit).

Beside the map a caller may commit, in the same transaction, its own ``state`` (key -> text,
e.g. counters) and ``log`` entries (text appended in order, e.g. the observations fed so far), so
what it reports about the run survives with the map (edge.pipeline.checkpoint does).
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from types import TracebackType

import numpy as np

from edge.errors import InputError
from edge.fusion.config import FusionConfig
from edge.fusion.drift import DriftMoments
from edge.fusion.estimate import TrackStatus
from edge.fusion.floor import FloorSums
from edge.fusion.heading_check import HeadingSums
from edge.fusion.history import History
from edge.fusion.ovality import OvalitySums
from edge.fusion.track import Track
from edge.fusion.treemap import TreeMap

#: what each schema added to the one before (schema k + 1 ran the first k): a store of an
#: older schema is upgraded in place by the rest (1: no drift moments, 2: no heading sums, 3: no
#: observation counts of the DBH sequence, 4: no outline sums, 5: no outline variances, 6: no
#: ovality sums, 7: no turn sums of the drift moments; missing moments and sums load as None,
#: missing counts as one observation per entry, missing outline sums as zeros: the whole
#: systematic DBH sigma common, as those schemas fused it; missing outline variances as zeros:
#: no outline scatter expected in the scatter floor; missing ovality sums as None: the Kalman
#: filter's DBH, as those schemas reported it; missing turn sums as zeros: the drift moments'
#: readings as they were fused, whatever heading correction they came with)
_MIGRATIONS = (
    "ALTER TABLE tracks ADD COLUMN drift BLOB",
    "ALTER TABLE tracks ADD COLUMN heading BLOB",
    "ALTER TABLE tracks ADD COLUMN dbh_counts BLOB",
    "ALTER TABLE tracks ADD COLUMN dbh_outline BLOB",
    "ALTER TABLE tracks ADD COLUMN dbh_outline_var BLOB",
    "ALTER TABLE tracks ADD COLUMN dbh_ovality BLOB",
    "ALTER TABLE tracks ADD COLUMN drift_turn BLOB",
)
SCHEMA_VERSION = str(len(_MIGRATIONS) + 1)
_UPGRADES = {str(k + 1): _MIGRATIONS[k:] for k in range(len(_MIGRATIONS))}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tracks (
    id INTEGER PRIMARY KEY,
    status TEXT NOT NULL,
    n_obs INTEGER NOT NULL,
    first_seen_ns INTEGER NOT NULL,
    last_seen_ns INTEGER NOT NULL,
    x BLOB NOT NULL,
    p BLOB NOT NULL,
    sys_w_pos REAL NOT NULL,
    sys_sum_pos BLOB NOT NULL,
    sys_w_dbh REAL NOT NULL,
    sys_sum_dbh REAL NOT NULL,
    dbh_t BLOB NOT NULL,
    dbh_values BLOB NOT NULL,
    dbh_sigmas BLOB NOT NULL,
    based_on TEXT NOT NULL,
    units TEXT NOT NULL,
    drift BLOB,
    heading BLOB,
    dbh_counts BLOB,
    dbh_outline BLOB,
    dbh_outline_var BLOB,
    dbh_ovality BLOB,
    drift_turn BLOB
);
CREATE TABLE IF NOT EXISTS log (seq INTEGER PRIMARY KEY, entry TEXT NOT NULL);
"""

_COLUMNS = (
    "id, status, n_obs, first_seen_ns, last_seen_ns, x, p, sys_w_pos, sys_sum_pos, sys_w_dbh, "
    "sys_sum_dbh, dbh_t, dbh_values, dbh_sigmas, based_on, units, drift, heading, dbh_counts, "
    "dbh_outline, dbh_outline_var, dbh_ovality, drift_turn"
)
_N_COLUMNS = 23


class StoreError(InputError):
    """A tree store file that is not a readable store (names the file and what to do)."""


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _row(track: Track) -> tuple:
    h = track.history
    return (
        track.track_id,
        track.status.value,
        track.n_obs,
        track.first_seen_ns,
        track.last_seen_ns,
        _f64(track.x),
        _f64(track.p_random),
        float(track.floor_sums.w_pos),
        _f64(track.floor_sums.sum_pos),
        float(track.floor_sums.w_dbh),
        float(track.floor_sums.sum_dbh),
        np.ascontiguousarray(h.t_ns, dtype="<i8").tobytes(),
        _f64(h.values_cm),
        _f64(h.sigmas_cm),
        json.dumps(list(track.based_on)),
        json.dumps(list(track.units)),
        None if track.drift is None else _drift_bytes(track.drift),
        None if track.heading is None else _f64(track.heading.to_array()),
        _f64(h.counts),
        _f64(track.floor_sums.outline_dbh.view(np.float64)),  # (real, imag) pairs
        _f64(track.floor_sums.outline_var_dbh),
        None if track.ovality is None else _f64(track.ovality.to_array()),
        None if track.drift is None else _f64(np.concatenate(
            [track.drift.sum_u, track.drift.sum_du.ravel(), track.drift.sum_uu.ravel()])),
    )


def _drift_bytes(m: DriftMoments) -> bytes:
    """Every field of the drift moments as IEEE doubles (the full 2 x 2 sums: bit for bit)."""
    parts = [m.anchor_en, [float(m.n)], m.sum_d, m.sum_dd, [m.sum_r], m.sum_c, [m.sum_other]]
    return (
        np.concatenate([np.ravel(np.asarray(v, dtype=np.float64)) for v in parts])
        .astype("<f8")
        .tobytes()
    )


def _drift(blob: bytes | None, turn: bytes | None = None) -> DriftMoments | None:
    """The drift moments of a ``drift`` blob and its ``drift_turn`` sums (None: zeros)."""
    if blob is None:
        return None
    a = np.frombuffer(blob, dtype="<f8")
    if a.shape != (15,):
        raise ValueError(f"drift moments need 15 values, got {a.size}")
    u = np.zeros(10) if turn is None else np.frombuffer(turn, dtype="<f8")
    if u.shape != (10,):
        raise ValueError(f"drift turn sums need 10 values, got {u.size}")
    return DriftMoments(
        a[0:2].copy(),
        int(a[2]),
        a[3:5].copy(),
        a[5:9].reshape(2, 2).copy(),
        float(a[9]),
        a[10:14].reshape(2, 2).copy(),
        float(a[14]),
        u[0:2].copy(),
        u[2:6].reshape(2, 2).copy(),
        u[6:10].reshape(2, 2).copy(),
    )


def _track(row: tuple) -> Track:
    (
        tid,
        status,
        n_obs,
        first,
        last,
        x,
        p,
        w_pos,
        s_pos,
        w_dbh,
        s_dbh,
        t,
        v,
        sg,
        based,
        units,
        drift,
        heading,
        counts,
        outline,
        outline_var,
        ovality,
        drift_turn,
    ) = row
    floor_sums = FloorSums(float(w_pos), np.frombuffer(s_pos, dtype="<f8").reshape(2, 2).copy(),
                           float(w_dbh), float(s_dbh))
    if outline is not None:  # (real, imag) pairs
        floor_sums.outline_dbh = np.frombuffer(outline, dtype="<f8").view(np.complex128).copy()
    if outline_var is not None:
        floor_sums.outline_var_dbh = np.frombuffer(outline_var, dtype="<f8").copy()
    return Track(
        int(tid),
        np.frombuffer(x, dtype="<f8"),
        np.frombuffer(p, dtype="<f8").reshape(3, 3),
        status=TrackStatus(status),
        n_obs=int(n_obs),
        first_seen_ns=int(first),
        last_seen_ns=int(last),
        floor_sums=floor_sums,
        history=History(np.frombuffer(t, dtype="<i8"), np.frombuffer(v, dtype="<f8"),
                        np.frombuffer(sg, dtype="<f8"),
                        None if counts is None else np.frombuffer(counts, dtype="<f8")),
        based_on=tuple(json.loads(based)),
        units=tuple(json.loads(units)),
        drift=_drift(drift, drift_turn),
        heading=None if heading is None else HeadingSums.from_array(
            np.frombuffer(heading, dtype="<f8")),
        ovality=None if ovality is None else OvalitySums.from_array(
            np.frombuffer(ovality, dtype="<f8")),
    )


class TreeStore:
    """A TreeMap persisted in the SQLite file ``path`` (created if absent).

    ``synchronous=FULL`` makes every committed batch survive a power cut as well as a kill -9.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: str | Path, *, synchronous: str = "FULL") -> None:
        self.path = Path(path)
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError("synchronous must be NORMAL or FULL")
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={synchronous}")
            self._db.executescript(_SCHEMA)
            version = self._meta().get("schema_version")
            if version in _UPGRADES:
                for statement in _UPGRADES[version]:
                    self._db.execute(statement)
                self._db.execute(
                    "UPDATE meta SET value = ? WHERE key = 'schema_version'", (SCHEMA_VERSION,)
                )
                version = SCHEMA_VERSION
        except sqlite3.DatabaseError as exc:
            raise StoreError(
                f"{self.path}: not a tree store ({exc}); remove it or name another file"
            ) from exc
        if version is not None and version != SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: tree store schema {version}, this edge reads {SCHEMA_VERSION}; "
                "start a new store"
            )

    def _meta(self) -> dict[str, str]:
        return dict(self._db.execute("SELECT key, value FROM meta").fetchall())

    def load(self, config: FusionConfig | None = None) -> TreeMap:
        """The stored map (an empty one for a new file) with ``config``."""
        treemap = TreeMap(config)
        try:
            meta = self._meta()
            rows = self._db.execute(f"SELECT {_COLUMNS} FROM tracks ORDER BY id").fetchall()
            tracks = [_track(r) for r in rows]
        except (sqlite3.DatabaseError, ValueError, KeyError) as exc:
            raise StoreError(f"{self.path}: damaged tree store ({exc}); start a new store") from exc
        clock = meta.get("clock_ns")
        treemap.restore(
            tracks,
            next_id=int(meta.get("next_id", "1")),
            batches=int(meta.get("batches", "0")),
            clock_ns=int(clock) if clock not in (None, "") else None,
            heading_applied=float(meta.get("heading_applied", "0.0")),
            stated_gnss_var=None if meta.get("stated_gnss_var", "None") == "None"
            else float(meta["stated_gnss_var"]),
        )
        return treemap

    @property
    def cursor(self) -> str | None:
        """The resume token saved with the last committed batch (None if none was given)."""
        return self._meta().get("cursor")

    def state(self) -> dict[str, str]:
        """The caller's ``state`` entries committed so far (see :meth:`save`)."""
        return {k[6:]: v for k, v in self._meta().items() if k.startswith("state.")}

    def log(self) -> list[str]:
        """The caller's ``log`` entries committed so far, in order (see :meth:`save`)."""
        try:
            return [r[0] for r in self._db.execute("SELECT entry FROM log ORDER BY seq")]
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: damaged tree store ({exc}); start a new store") from exc

    def save(
        self,
        treemap: TreeMap,
        *,
        cursor: str | None = None,
        state: dict[str, str] | None = None,
        log: Sequence[str] = (),
    ) -> None:
        """Commit the tracks changed and removed since the last save, the counters and, if
        given, ``cursor`` (a caller's resume token, e.g. the log time of the last message fed),
        ``state`` (the caller's key -> text, replacing those keys) and ``log`` (text entries
        appended to the caller's log) as one transaction."""
        changed, removed = treemap.drain_changes()
        tracks = [treemap.track(i) for i in changed]
        self._commit(
            tracks, removed, treemap, replace_all=False, cursor=cursor, state=state, log=log
        )

    def save_all(self, treemap: TreeMap, *, cursor: str | None = None) -> None:
        """Replace the stored state with the whole map, as one transaction."""
        treemap.drain_changes()
        self._commit(treemap.tracks(), [], treemap, replace_all=True, cursor=cursor)

    def _commit(
        self,
        tracks: list[Track],
        removed: list[int],
        treemap: TreeMap,
        *,
        replace_all: bool,
        cursor: str | None,
        state: dict[str, str] | None = None,
        log: Sequence[str] = (),
    ) -> None:
        meta = {
            "schema_version": SCHEMA_VERSION,
            "next_id": str(treemap.next_id),
            "batches": str(treemap.batches),
            "clock_ns": "" if treemap.clock_ns is None else str(treemap.clock_ns),
            "heading_applied": repr(treemap.heading_applied),
            "stated_gnss_var": repr(treemap.stated_gnss_var),
            "config": json.dumps(asdict(treemap.config), sort_keys=True),
        }
        if cursor is not None:
            meta["cursor"] = cursor
        meta |= {f"state.{k}": v for k, v in (state or {}).items()}
        placeholders = ", ".join("?" * _N_COLUMNS)
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            if replace_all:
                db.execute("DELETE FROM tracks")
                db.execute("DELETE FROM log")
            db.executemany("DELETE FROM tracks WHERE id = ?", [(i,) for i in removed])
            db.executemany(
                f"INSERT OR REPLACE INTO tracks ({_COLUMNS}) VALUES ({placeholders})",
                [_row(t) for t in tracks],
            )
            db.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", meta.items())
            db.executemany("INSERT INTO log (entry) VALUES (?)", [(e,) for e in log])
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> TreeStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def remove_store(path: str | Path) -> None:
    """Delete a store file and its WAL and shared-memory companions (absent ones are fine)."""
    path = Path(path)
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        p.unlink(missing_ok=True)
