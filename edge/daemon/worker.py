"""The ``pipeline`` thread of the daemon: the one consumer of the pipeline queue.

It owns the :class:`~edge.pipeline.pipeline.Pipeline`, the tree store and the outputs (nothing
else touches them, so they need no locks). Every ``outputs_period_s`` it commits the tree map to
``trees.sqlite`` (SQLite WAL, with the site origin in the resume token) and rewrites
inventory.csv / inventory.geojson atomically (and consensus.csv in a mesh); at the end it also
writes report.json. At shutdown it processes what is queued for at most ``drain_deadline``.

Latency, per map update (a window whose observations were folded into the tree map), in ms on
the host's UTC clock: ``trigger`` from the receive stamp of the message whose push completed the
window to the end of the update (queueing + processing: what the daemon adds);
``sensor_to_map`` from the sensor stamp of the window's newest LiDAR point to the end of the
update (includes the wait for the pose to cover the window; the LiDAR clock is taken as UTC, as
a PPS-disciplined Velodyne's is); ``sensor_to_summary`` to the tree summaries handed to Zenoh.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np

from drivers.messages import RawMessage
from edge import __version__, heap
from edge.daemon.queues import KindQueue, QueueClosed
from edge.fusion.store import TreeStore
from edge.outputs.geojson import write_geojson
from edge.outputs.inventory import rows_from_trees, write_inventory
from edge.outputs.report import ReportBuilder, write_report
from edge.pipeline.pipeline import Pipeline

log = logging.getLogger("edge.daemon")

_LATENCY_KEEP = 200_000


class WorkerError(RuntimeError):
    """The pipeline thread could not start (the tree store cannot be opened)."""


def _percentiles(values: deque[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.fromiter(values, dtype=np.float64, count=len(values))
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": round(float(p50), 2), "p99": round(float(p99), 2),
            "max": round(float(a.max()), 2)}


class _NoGyroLog:
    """What the daemon's pipeline has instead of a GyroLog (see PipelineWorker)."""

    def add(self, _sensor_ns: int, _data: object) -> None:
        return None


class PipelineWorker:
    """The ``pipeline`` thread: queue -> Pipeline; the tree store; the periodic outputs."""

    def __init__(
        self,
        pipeline: Pipeline,
        queue: KindQueue,
        out_dir: Path,
        *,
        store_path: Path,
        resume: bool,
        outputs_period_s: float,
        pose_keep_s: float = 30.0,
    ) -> None:
        """``pose_keep_s``: pose samples older than this before the newest measurement window
        are forgotten (no later query reads them), so the memory stays flat on a long drive."""
        self.pipeline = pipeline
        self.queue = queue
        self.out_dir = out_dir
        self.store_path = store_path
        self.resume = resume
        self.outputs_period_s = outputs_period_s
        self.processed: Counter[str] = Counter()
        self.errors = 0
        self.heartbeat = time.monotonic()
        self.latency_trigger_ms: deque[float] = deque(maxlen=_LATENCY_KEEP)
        self.latency_sensor_ms: deque[float] = deque(maxlen=_LATENCY_KEEP)
        self.snapshot: dict[str, Any] = {}
        self.error: BaseException | None = None
        self.started = threading.Event()
        self.finished = threading.Event()
        self._thread: threading.Thread | None = None
        self._store: TreeStore | None = None
        self.mesh: Any = None  # edge.mesh.MeshNode when the unit is in a mesh
        # report.json's sums, fed as observations arrive; the pipeline's own list is emptied
        # after each push so a daemon that runs for days keeps a flat memory
        self.report = ReportBuilder()
        self.observations = 0
        self.drain_deadline: float | None = None  # monotonic; set at shutdown
        self._trees = 0
        self._trees_at = -1e9
        self.not_processed = 0
        self.latency_summary_ms: deque[float] = deque(maxlen=_LATENCY_KEEP)
        self.pose_keep_ns = int(pose_keep_s * 1e9)
        self._completed_by: deque[int] = deque()  # host_ns, per window assembled, not fused
        self.pose_trimmed = 0
        self._heap = heap.HeapTrimmer()  # freed buffers back to the system (edge.heap)
        # a live run writes no time-alignment report (report.json's time_alignment is the
        # replay's), so the daemon keeps no gyro history: it would grow without end (16 bytes
        # an IMU record)
        pipeline.gyro = _NoGyroLog()  # type: ignore[assignment]

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="pipeline", daemon=True)
        self._thread.start()
        if not self.started.wait(30.0):
            raise WorkerError("the pipeline thread did not start within 30 s")
        if self.error is not None:
            raise WorkerError(f"the pipeline thread failed to start: {self.error}")

    def join(self, timeout_s: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout_s)
            return not self._thread.is_alive()
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------------------- thread
    def _open_store(self) -> None:
        p = self.pipeline
        self._store = TreeStore(self.store_path)
        cursor = self._store.cursor
        if self.resume and cursor:
            state = json.loads(cursor)
            p.resume(self._store.load(p.config.fusion), 0, state.get("lidar_noise"))
            origin = state.get("site_origin")
            if origin is not None and p.gnss.site is None:
                from edge.pose import SiteFrame

                p.gnss.site = SiteFrame(tuple(float(v) for v in origin))
            log.info("resumed %d tracks from %s (site origin %s)", len(p.tree_map),
                     self.store_path, origin)
        elif cursor:
            log.info("resume = false: the tree store %s is replaced", self.store_path)
            self._store.save_all(p.tree_map, cursor=self._cursor())

    def _cursor(self) -> str:
        site = self.pipeline.site
        return json.dumps({"site_origin": list(site.origin) if site else None,
                           "lidar_noise": self.pipeline.lidar_noise.state(),
                           "saved_ns": time.time_ns()})

    def _run(self) -> None:
        try:
            self._open_store()
        except Exception as exc:
            self.error = exc
            self.started.set()
            self.finished.set()
            return
        self.started.set()
        next_outputs = time.monotonic() + self.outputs_period_s
        next_snapshot = 0.0
        p = self.pipeline
        try:
            while True:
                try:
                    msg = self.queue.get(timeout_s=0.25)
                except QueueClosed:
                    break
                now = time.monotonic()
                self.heartbeat = now
                if msg is not None:
                    self._push(msg)
                if self.drain_deadline is not None and now > self.drain_deadline:
                    self._abandon_backlog()
                    break
                elif hasattr(p, "poll"):  # measurement results from the worker process
                    self._fold(p.poll, None)
                if now >= next_snapshot:
                    self._trim_pose()
                    self._heap.maybe()
                    self.snapshot = self._snapshot()
                    next_snapshot = now + 1.0
                if now >= next_outputs:
                    self.write_outputs(final=False)
                    next_outputs = now + self.outputs_period_s
            p.finish()
            self.write_outputs(final=True)
        except Exception as exc:  # the last resort: log, keep what can be kept
            self.error = exc
            log.exception("pipeline thread failed; writing what it has")
            try:
                self.write_outputs(final=True)
            except Exception:
                log.exception("writing the outputs after the failure failed too")
        finally:
            self.snapshot = self._snapshot()
            if self._store is not None:
                self._store.close()
            self.finished.set()

    def _abandon_backlog(self) -> None:
        while True:
            try:
                if self.queue.get(timeout_s=0) is None:
                    break
            except QueueClosed:
                break
            self.not_processed += 1
        log.warning("shutdown: %d queued messages not processed within the drain time (they are "
                    "in the recording, if it was on)", self.not_processed)

    def _push(self, msg: RawMessage) -> None:
        if self._fold(self.pipeline.push, msg):
            self.processed[type(msg).__name__] += 1

    def _fold(self, step: Any, msg: RawMessage | None) -> bool:
        """Run ``step(msg)`` (a push, or with ``msg`` None a poll) and take the observations
        it fused into the map: report sums, latency, the summary to the mesh. False if it
        failed (counted and logged; the daemon goes on)."""
        p = self.pipeline
        windows = p.windows
        assembled = p.lidar.counters["windows"]
        try:
            if msg is None:
                step()
            else:
                step(msg)
        except Exception:
            self.errors += 1
            if self.errors <= 10 or self.errors % 1000 == 0:
                log.exception("pipeline: a %s failed (%d so far); going on",
                              type(msg).__name__ if msg is not None else "poll", self.errors)
            return False
        if msg is not None:  # the receive stamp of the message that completed each window
            self._completed_by.extend([msg.host_ns] * (p.lidar.counters["windows"] - assembled))
        trigger_ns = None
        for _ in range(min(p.windows - windows, len(self._completed_by))):
            trigger_ns = self._completed_by.popleft()
        if found := p.take_observations():
            self.report.add_observations(found)
            self.observations += len(found)
            done = time.time_ns()
            if trigger_ns is not None:
                self.latency_trigger_ms.append((done - trigger_ns) / 1e6)
            # the newest LiDAR point of the newest window just fused into the map
            window_t = p.window_t_ns if p.windows > windows else None
            if window_t is not None:
                self.latency_sensor_ms.append((done - window_t) / 1e6)
            if self.mesh is not None:
                self._publish_summary(full=False)
                if window_t is not None:
                    self.latency_summary_ms.append((time.time_ns() - window_t) / 1e6)
        return True

    def _trim_pose(self) -> None:
        """Forget pose samples more than ``pose_keep_ns`` before the newest fix, or before the
        newest fused window if that is older (a LiDAR clock behind the GNSS): the rotations
        still waiting and the camera frames they take are newer than that."""
        track = self.pipeline.track
        span = track.span_ns
        if span is None:
            return
        t = span[1]
        if self.pipeline.window_t_ns is not None:
            t = min(t, self.pipeline.window_t_ns)
        self.pose_trimmed += track.trim_before(t - self.pose_keep_ns)

    def _publish_summary(self, *, full: bool) -> None:
        """The changed trees out to the mesh now (a map update happens at the window rate, a
        few Hz, below the mesh's own rate limit)."""
        from edge.mesh.evidence import own_evidence

        try:
            ev = own_evidence(self.pipeline.tree_map)
            self.mesh.publish(ev.trees, ev.sys_pos, ev.sys_dbh)
            self.mesh.flush(full=full)
        except Exception:
            self.errors += 1
            log.exception("mesh: publishing the summary failed; going on")

    def _tree_count(self) -> int:
        """Reported trees (what inventory.csv lists), recounted at most every 5 s: the count
        costs O(trees)."""
        now = time.monotonic()
        if now - self._trees_at >= 5.0 or self.finished.is_set() or self.drain_deadline:
            self._trees = len(self.pipeline.tree_map.reported())
            self._trees_at = now
        return self._trees

    def _snapshot(self) -> dict[str, Any]:
        p = self.pipeline
        return {
            "processed": dict(self.processed),
            "errors": self.errors,
            "not_processed_at_shutdown": self.not_processed,
            "trees": self._tree_count(),
            "tracks": len(p.tree_map),
            "observations": self.observations,
            "windows": int(p.lidar.counters.get("windows", 0)),
            "no_pose_scans": int(p.lidar.counters.get("no_pose", 0)),
            "pose_samples_trimmed": self.pose_trimmed,
            "site": p.site is not None,
            "latency_ms": {
                "trigger": _percentiles(self.latency_trigger_ms),
                "sensor_to_map": _percentiles(self.latency_sensor_ms),
                "sensor_to_summary": _percentiles(self.latency_summary_ms),
            },
        }

    def write_outputs(self, *, final: bool) -> None:
        """Commit the map to the store and rewrite inventory.csv/.geojson (and, when ``final``,
        report.json)."""
        p = self.pipeline
        start = time.perf_counter()
        if self._store is not None:
            self._store.save(p.tree_map, cursor=self._cursor())
        if p.site is None:
            if final:
                log.warning("no valid GNSS fix: the inventory is empty")
            rows = []
            origin = (0.0, 0.0, 0.0)
        else:
            rows = rows_from_trees(p.tree_map.trees(), p.site.origin)
            origin = p.site.origin
        write_inventory(self.out_dir / "inventory.csv", rows)
        write_geojson(self.out_dir / "inventory.geojson", rows, origin)
        if self.mesh is not None:
            if final:
                self._publish_summary(full=True)
            write_inventory(self.out_dir / "consensus.csv", self.mesh.consensus_rows())
        if final:
            builder = self.report
            builder.add_observations(p.take_observations())  # any left by finish()
            builder.rejections = Counter(p.rejections)
            for stage, seconds in sorted(p.timings.items()):
                builder.add_timing(stage, seconds)
            extra: dict[str, Any] = {
                "edge": __version__,
                "pipeline": p.counter_report(),
                "lidar_noise_check": p.lidar_noise.report(),
                # where the windows ran: split in two, and their frames detected ahead
                "window_queue": {"windows_split": p.window_queue.windows_split,
                                 "early_detections": p.window_queue.early_detections,
                                 "early_detections_used": p.window_queue.early_used},
                "site_origin": list(p.site.origin) if p.site else None,
                "heading_check": p.heading_report(),
            }
            write_report(self.out_dir / "report.json", builder.build(p.tree_map, extra=extra))
        log.info("outputs: %d trees -> %s in %.0f ms%s", len(rows), self.out_dir / "inventory.csv",
                 1000 * (time.perf_counter() - start), " (final)" if final else "")
