"""Checkpoint and resume of a pipeline's tree map: what makes a kill -9 and a restart give the same
map with no duplicates.

The tree map is committed to a :class:`edge.fusion.store.TreeStore` (SQLite, WAL, one transaction
per checkpoint) every ``interval_s`` of data time, at a window boundary, together with a
:class:`Cursor`: the run's key and the number of measurement windows the map holds. The pipeline
is deterministic, so a restarted replay that feeds the recording from its start rebuilds exactly
the same pose track, ground map and windows; the first ``cursor.windows`` windows are passed over
(not measured, not fused: the restored map already holds them) and fusion goes on from the next
one, so the final map is the one of an uninterrupted run, bit for bit.

The key binds a checkpoint to its input: edge version, effective config, rig and a fingerprint of
the recording (size and SHA-256 of its first and last MiB). A checkpoint with another key, or a
damaged one, is discarded with a warning and the run starts fresh (the recording is the source of
truth; nothing is lost).

API (replay and the live daemon):

- ``Checkpoint.open(path, key, fresh=False)``: the store, and the cursor of a matching checkpoint;
- ``checkpoint.restore(pipeline)``: the stored map into the pipeline, and the window count to pass
  over (a live daemon that does not re-feed old data calls it too: the skip then never triggers,
  because its windows start after the restart anyway; it keys its store with a key of its own
  choosing, e.g. the unit id and config);
- ``checkpoint.save(pipeline, complete=False)``: commit now (at a window boundary);
- :class:`CheckpointSink`: a RawSink around the pipeline that saves every ``interval_s`` of data
  time and calls the ``on_tick`` hooks (e.g. the Foxglove scene writer) on their own interval.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from types import TracebackType

import numpy as np

from drivers.messages import RawMessage
from edge import __version__
from edge.fusion.store import StoreError, TreeStore, remove_store
from edge.measure.types import StemObservation
from edge.outputs.scene import SceneFile
from edge.pipeline.pipeline import Pipeline

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "treemap.sqlite"
_MIB = 1 << 20


def recording_fingerprint(path: str | Path) -> str:
    """Size and SHA-256 of the first and last MiB of a file (hex): cheap for any file size."""
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with path.open("rb") as f:
        h.update(f.read(_MIB))
        if size > _MIB:
            f.seek(max(size - _MIB, _MIB))
            h.update(f.read(_MIB))
    return h.hexdigest()


def run_key(recording: str | Path, rig_text: str, config_toml: str) -> str:
    """The key of one replay's input: edge version, recording fingerprint, rig and config."""
    h = hashlib.sha256()
    for part in (__version__, recording_fingerprint(recording), rig_text, config_toml):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def observation_json(obs: StemObservation) -> str:
    """One observation as JSON text (arrays as nested lists; floats round-trip exactly)."""
    d: dict[str, object] = {}
    for f in fields(obs):
        v = getattr(obs, f.name)
        d[f.name] = {"ndarray": np.asarray(v).tolist()} if isinstance(v, np.ndarray) else v
    return json.dumps(d, sort_keys=True, default=_plain)


def _plain(value: object) -> object:
    """numpy scalars and arrays nested in an observation's dicts, as JSON values."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def observation_from_json(text: str) -> StemObservation:
    d = json.loads(text)
    for k, v in d.items():
        if isinstance(v, dict) and set(v) == {"ndarray"}:
            d[k] = np.asarray(v["ndarray"], dtype=np.float64)
        elif isinstance(v, list):  # a tuple field
            d[k] = tuple(v)
    return StemObservation(**d)


@dataclass(frozen=True)
class Cursor:
    """Where a checkpoint stands: ``windows`` measurement windows are in the map, the last one
    ending at ``t_ns`` (int64 ns, None before the first window); ``complete`` after ``finish``."""

    key: str
    windows: int
    t_ns: int | None
    complete: bool = False

    def token(self) -> str:
        return json.dumps(
            {
                "key": self.key,
                "windows": self.windows,
                "t_ns": self.t_ns,
                "complete": self.complete,
            },
            sort_keys=True,
        )

    @classmethod
    def parse(cls, token: str | None) -> Cursor | None:
        if token is None:
            return None
        try:
            d = json.loads(token)
            return cls(str(d["key"]), int(d["windows"]), d["t_ns"], bool(d["complete"]))
        except (ValueError, KeyError, TypeError):
            return None


class Checkpoint:
    """One checkpoint file and the cursor it was opened at (``resumed``: None for a fresh run)."""

    def __init__(self, store: TreeStore, key: str, resumed: Cursor | None) -> None:
        self.store = store
        self.key = key
        self.resumed = resumed
        self.saves = 0
        self._unlogged: list[StemObservation] = []  # observations for the next save's log
        self._merged = resumed is None

    @classmethod
    def open(cls, path: str | Path, key: str, *, fresh: bool = False) -> Checkpoint:
        """Open (or create) the checkpoint at ``path``. An old one is resumed only when it has
        this ``key``, is not complete (a finished run is replayed afresh, so its report is whole)
        and ``fresh`` is False; otherwise it is removed."""
        path = Path(path)
        if fresh:
            remove_store(path)
        elif path.exists():
            reason = None
            try:
                with TreeStore(path) as old:
                    cursor = Cursor.parse(old.cursor)
                    old.load()
            except StoreError as exc:
                cursor, reason = None, str(exc)
            if cursor is not None and cursor.key == key and cursor.complete:
                log.info("%s: the previous run completed; starting fresh", path)
                remove_store(path)
            elif cursor is None or cursor.key != key:
                if reason is None:
                    reason = (
                        "it holds no checkpoint yet"
                        if cursor is None
                        else "it is from another recording, rig, config or edge version"
                    )
                log.warning("%s: starting fresh: %s", path, reason)
                remove_store(path)
            else:
                log.info("%s: resuming after window %d", path, cursor.windows)
                return cls(TreeStore(path), key, cursor)
        return cls(TreeStore(path), key, None)

    def restore(self, pipeline: Pipeline) -> int:
        """Put the stored map into ``pipeline``; returns the windows it will pass over."""
        if self.resumed is None:
            return 0
        noise = self.store.state().get("lidar_noise")
        pipeline.resume(self.store.load(pipeline.config.fusion), self.resumed.windows,
                        None if noise is None else json.loads(noise))
        return self.resumed.windows

    def log(self, observations: list[StemObservation]) -> None:
        """Observations fused since the last save, for the next save's log."""
        self._unlogged += observations

    def save(self, pipeline: Pipeline, *, complete: bool = False) -> Cursor:
        """Commit the map with its cursor, the pipeline's counters, rejections and LiDAR noise
        reading (edge.pipeline.lidar_noise) and the observations logged since the last save, as
        one transaction (call at a window boundary, right after a ``push``)."""
        if not self._merged:
            raise RuntimeError("a resumed pipeline is saved only after it passed the restore point")
        cursor = Cursor(self.key, pipeline.windows, pipeline.window_t_ns, complete)
        state = {
            "counters": json.dumps(dict(sorted(pipeline.counters.items()))),
            "rejections": json.dumps(dict(sorted(pipeline.rejections.items()))),
            "lidar_noise": json.dumps(pipeline.lidar_noise.state()),
        }
        self.store.save(
            pipeline.tree_map,
            cursor=cursor.token(),
            state=state,
            log=[observation_json(o) for o in self._unlogged],
        )
        self._unlogged = []
        self.saves += 1
        return cursor

    def catch_up(self, pipeline: Pipeline) -> list[StemObservation] | None:
        """Once a resumed pipeline has passed over the restored windows (call after each
        ``push``): give it the counters and rejections an uninterrupted run has at this point,
        and return the observations the store logged before the restart (once; [] afterwards
        and for a fresh run), so the run's report is whole. None while it still passes over."""
        if self._merged:
            return []
        if pipeline.windows < pipeline.resume_windows:
            return None
        state = self.store.state()
        pipeline.counters.clear()
        pipeline.counters.update(json.loads(state.get("counters", "{}")))
        pipeline.rejections.clear()
        pipeline.rejections.update(json.loads(state.get("rejections", "{}")))
        self._merged = True
        return [observation_from_json(t) for t in self.store.log()]

    def describe(self) -> dict[str, object]:
        """For report.json: whether this run resumed, and from where."""
        r = self.resumed
        return {
            "file": self.store.path.name,
            "resumed": r is not None,
            "windows_restored": 0 if r is None else r.windows,
            "restored_t_ns": None if r is None else r.t_ns,
            "checkpoints": self.saves,
        }

    def close(self) -> None:
        self.store.close()

    def __enter__(self) -> Checkpoint:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class CheckpointSink:
    """A RawSink: feeds ``pipeline`` and, when a window completes and the data time has moved
    ``interval_s`` past the last checkpoint, saves one; each ``(name, interval_s, hook)`` of
    ``on_tick`` is called likewise with the pipeline when its own interval has passed. The time
    spent goes into ``pipeline.timings`` under "checkpoint" and each hook's name.
    :meth:`finish` flushes the pipeline, then saves the final (complete) state and calls every
    hook once more.

    The observations the pipeline fuses are taken from it as they come (so a long run holds
    none): into the checkpoint's log and to ``on_observations`` (e.g. report.json's sums), those
    a resumed run restored from the store first."""

    def __init__(
        self,
        pipeline: Pipeline,
        checkpoint: Checkpoint | None,
        *,
        on_observations: Callable[[list[StemObservation]], None],
        interval_s: float = 1.0,
        on_tick: tuple[tuple[str, float, Callable[[Pipeline], None]], ...] = (),
    ) -> None:
        self.pipeline = pipeline
        self.checkpoint = checkpoint
        self.on_observations = on_observations
        self._windows = pipeline.windows
        hooks: list[tuple[str, int, Callable[[Pipeline], None]]] = []
        if checkpoint is not None:
            hooks.append(("checkpoint", int(interval_s * 1e9), lambda p: checkpoint.save(p)))
        hooks += [(name, int(s * 1e9), hook) for name, s, hook in on_tick]
        self._hooks = hooks
        self._next: list[int | None] = [None] * len(hooks)

    def _call(self, name: str, hook: Callable[[Pipeline], None]) -> None:
        start = time.perf_counter()
        hook(self.pipeline)
        self.pipeline.timings[name] += time.perf_counter() - start

    def push(self, msg: RawMessage) -> None:
        p = self.pipeline
        p.push(msg)
        if p.windows == self._windows or p.window_t_ns is None:
            return
        self._windows = p.windows
        if not self._take_observations():
            return  # still passing over windows the restored map holds
        if p.windows <= p.resume_windows:
            return
        t = p.window_t_ns
        for k, (name, every, hook) in enumerate(self._hooks):
            due = self._next[k]
            if due is None:
                self._next[k] = t + every
            elif t >= due:
                self._call(name, hook)
                self._next[k] = t + every

    def _take_observations(self) -> bool:
        """Hand the fused observations on (see the class doc); False while a resumed run still
        passes over the restored windows (it fuses none then)."""
        found = self.pipeline.take_observations()
        if self.checkpoint is not None:
            restored = self.checkpoint.catch_up(self.pipeline)
            if restored is None:
                return False
            self.on_observations(restored)
            self.checkpoint.log(found)
        self.on_observations(found)
        return True

    def finish(self) -> None:
        self.pipeline.finish()
        if self._take_observations() and self.checkpoint is not None:
            self._call("checkpoint", lambda p: self.checkpoint.save(p, complete=True))
        elif self.checkpoint is not None:
            log.warning("the replay ended before the restored windows: the checkpoint is kept")
        for name, _, hook in self._hooks[1 if self.checkpoint is not None else 0 :]:
            self._call(name, hook)


def scene_tick(scene: SceneFile) -> Callable[[Pipeline], None]:
    """A CheckpointSink hook writing the pipeline's confirmed trees into ``scene`` at the last
    window's end time, each over its local ground height (nothing before the site origin)."""

    def tick(pipeline: Pipeline) -> None:
        site = pipeline.site
        if site is None or pipeline.window_t_ns is None:
            return
        trees = pipeline.tree_map.trees()
        east = np.array([t.east_m for t in trees], dtype=np.float64)
        north = np.array([t.north_m for t in trees], dtype=np.float64)
        ground = pipeline.ground.heights(east, north) if trees else None
        scene.write(trees, site.origin, pipeline.window_t_ns, ground_z=ground)

    return tick
