"""The tree map on disk: SQLite in WAL mode, one transaction per update batch.

A process killed with SIGKILL loses at most the batch it was applying: every :meth:`TreeStore.save`
commits the batch's changed and removed tracks and the map's counters (``next_id``, ``batches``,
``clock_ns``) in one transaction, so the file always holds the state after some whole batch. A
restart :meth:`TreeStore.load`s it and feeds the batches after ``TreeMap.batches`` again (or
resumes after the caller's own ``cursor`` token, committed with the batch): the map goes on exactly
as an uninterrupted run (floats are stored as IEEE doubles, bit for bit).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict
from pathlib import Path
from types import TracebackType

import numpy as np

from edge.errors import InputError
from edge.fusion.config import FusionConfig
from edge.fusion.track import Track, TrackStatus
from edge.fusion.treemap import TreeMap

SCHEMA_VERSION = "1"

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
    units TEXT NOT NULL
);
"""

_COLUMNS = (
    "id, status, n_obs, first_seen_ns, last_seen_ns, x, p, sys_w_pos, sys_sum_pos, sys_w_dbh, "
    "sys_sum_dbh, dbh_t, dbh_values, dbh_sigmas, based_on, units"
)


class StoreError(InputError):
    """A tree store file that is not a readable store (names the file and what to do)."""


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _row(track: Track) -> tuple:
    t, values, sigmas = track.dbh_sequence
    return (
        track.track_id,
        track.status.value,
        track.n_obs,
        track.first_seen_ns,
        track.last_seen_ns,
        _f64(track.x),
        _f64(track.p_random),
        float(track.sys_w_pos),
        _f64(track.sys_sum_pos),
        float(track.sys_w_dbh),
        float(track.sys_sum_dbh),
        np.ascontiguousarray(t, dtype="<i8").tobytes(),
        _f64(values),
        _f64(sigmas),
        json.dumps(list(track.based_on)),
        json.dumps(list(track.units)),
    )


def _track(row: tuple) -> Track:
    (tid, status, n_obs, first, last, x, p, w_pos, s_pos, w_dbh, s_dbh, t, v, sg, based, units) = (
        row
    )
    return Track(
        int(tid),
        np.frombuffer(x, dtype="<f8"),
        np.frombuffer(p, dtype="<f8").reshape(3, 3),
        status=TrackStatus(status),
        n_obs=int(n_obs),
        first_seen_ns=int(first),
        last_seen_ns=int(last),
        sys_w_pos=float(w_pos),
        sys_sum_pos=np.frombuffer(s_pos, dtype="<f8").reshape(2, 2),
        sys_w_dbh=float(w_dbh),
        sys_sum_dbh=float(s_dbh),
        dbh_t_ns=np.frombuffer(t, dtype="<i8"),
        dbh_values_cm=np.frombuffer(v, dtype="<f8"),
        dbh_sigmas_cm=np.frombuffer(sg, dtype="<f8"),
        based_on=tuple(json.loads(based)),
        units=tuple(json.loads(units)),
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
        )
        return treemap

    @property
    def cursor(self) -> str | None:
        """The resume token saved with the last committed batch (None if none was given)."""
        return self._meta().get("cursor")

    def save(self, treemap: TreeMap, *, cursor: str | None = None) -> None:
        """Commit the tracks changed and removed since the last save, the counters and, if
        given, ``cursor`` (a caller's resume token, e.g. the log time of the last message fed)
        as one transaction."""
        changed, removed = treemap.drain_changes()
        tracks = [treemap.track(i) for i in changed]
        self._commit(tracks, removed, treemap, replace_all=False, cursor=cursor)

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
    ) -> None:
        meta = {
            "schema_version": SCHEMA_VERSION,
            "next_id": str(treemap.next_id),
            "batches": str(treemap.batches),
            "clock_ns": "" if treemap.clock_ns is None else str(treemap.clock_ns),
            "config": json.dumps(asdict(treemap.config), sort_keys=True),
        }
        if cursor is not None:
            meta["cursor"] = cursor
        placeholders = ", ".join("?" * 16)
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            if replace_all:
                db.execute("DELETE FROM tracks")
            db.executemany("DELETE FROM tracks WHERE id = ?", [(i,) for i in removed])
            db.executemany(
                f"INSERT OR REPLACE INTO tracks ({_COLUMNS}) VALUES ({placeholders})",
                [_row(t) for t in tracks],
            )
            db.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", meta.items())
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
