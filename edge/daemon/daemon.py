"""The live daemon: drivers -> bounded queue -> the pipeline thread; recorder; status; shutdown.

Threads (names as ``ps -L`` / py-spy show them):

- ``velodyne-udp``, ``serial:<port>`` (GNSS, IMU), ``oak-drain`` or ``camera-recording``: the
  drivers' own receive threads. Each pushes every message into the :class:`Intake`, which hands
  it to the pipeline queue (:class:`edge.daemon.queues.KindQueue`, bounded per kind: LiDAR
  rejected-and-counted at the bound, the newest camera frame wins) and to the recorder queue.
  Neither push blocks.
- ``pipeline``: :class:`edge.daemon.worker.PipelineWorker`, the one consumer of the pipeline
  queue; owns the Pipeline, the tree store and the outputs.
- ``recorder``: :class:`edge.daemon.recording.RotatingRecorder`.
- main thread: signals, sd_notify (READY, WATCHDOG while the pipeline thread makes progress,
  STOPPING), the periodic status (log line in logfmt + Zenoh + status.json).

Shutdown (SIGTERM, SIGINT): the sources stop (what the sockets hold is drained), the pipeline
thread processes what is queued (for at most ``daemon.shutdown_drain_s``), flushes the
pipeline, commits the map and writes inventory.csv, inventory.geojson, report.json; the recorder
writes what it holds and closes its file; the final status goes to the log, Zenoh and
``daemon.json``.

Latency figures: see :mod:`edge.daemon.worker`.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivers.messages import (
    RawMessage,
)
from edge import __version__
from edge.daemon.config import DaemonConfig, check_daemon_config
from edge.daemon.logs import logfmt
from edge.daemon.procstats import CpuMeter, memory_kib, thread_cpu_s
from edge.daemon.queues import KindQueue
from edge.daemon.recording import RotatingRecorder
from edge.daemon.sources import DaemonError, start_sources
from edge.daemon.status import MeshStatus, NullStatus, StatusPublisher, ZenohStatus
from edge.daemon.systemd import Notifier, watchdog_interval_s
from edge.daemon.worker import PipelineWorker, WorkerError
from edge.errors import ConfigError
from edge.outputs.inventory import write_text_atomic
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.rig import Rig, load_rig

log = logging.getLogger("edge.daemon")

_KINDS = ("lidar", "nmea", "xbus", "camera")


class Intake:
    """The RawSink every driver thread pushes into: the pipeline queue and the recorder."""

    def __init__(self, queue: KindQueue, recorder: RotatingRecorder | None) -> None:
        self.queue = queue
        self.recorder = recorder

    def push(self, msg: RawMessage) -> None:
        self.queue.push(msg)
        if self.recorder is not None:
            self.recorder.push(msg)


class Daemon:
    """``edge run``: build from the config, ``run()`` until SIGTERM/SIGINT (or ``request_stop``),
    then shut down cleanly. Returns the exit status."""

    def __init__(self, config: EdgeConfig, *, source: str = "edge.toml") -> None:
        self.config = config
        self.dc: DaemonConfig = config.daemon
        check_daemon_config(self.dc, source)
        self.source = source
        self.rig: Rig = load_rig(self.dc.rig)
        self.out_dir = Path(self.dc.output_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DaemonError(f"{source}: daemon.output_dir {self.out_dir}: {exc}") from exc
        self.stop_event = threading.Event()
        self._signal: int | None = None  # the SIGTERM / SIGINT received (request_stop)
        self.notifier = Notifier()
        self.cpu = CpuMeter()
        self.peak_pss_kib = 0  # the largest pss_kib of the status samples so far
        self.start_mono = time.monotonic()
        self._last_rates: tuple[float, Counter[str]] = (self.start_mono, Counter())
        self.sources: list[Any] = []
        self.mesh: Any = None
        self.status_pub: StatusPublisher = NullStatus()
        self.recorder: RotatingRecorder | None = None
        q = self.dc.queues
        self.queue = KindQueue(
            "pipeline",
            {"lidar": q.lidar, "camera": q.camera, "nmea": q.nmea, "xbus": q.xbus},
            {"camera": "newest"},
        )
        write_text_atomic(self.out_dir / "config.toml", config.to_toml())

    # ------------------------------------------------------------------------------ sources
    def _build_recorder(self) -> None:
        rc = self.dc.recording
        if not rc.enabled:
            return
        directory = Path(rc.dir) if rc.dir else self.out_dir / "recordings"
        self.recorder = RotatingRecorder(
            directory,
            rc,
            self.config.recording,
            rig_toml=self.rig.to_toml(),
            config_toml=self.config.to_toml(),
            queue_bound=self.dc.queues.recorder,
        )

    def _start_sources(self, intake: Intake) -> None:
        start_sources(self.dc, self.rig, intake, self.source, self.sources)

    def _stop_sources(self) -> None:
        for src in reversed(self.sources):
            try:
                src.stop()
            except Exception:
                log.exception("stopping %s failed", type(src).__name__)

    # --------------------------------------------------------------------------------- run
    def request_stop(self, signum: int | None = None, _frame: Any = None) -> None:
        """Stop the daemon. As the SIGTERM / SIGINT handler (``signum``) it only records the
        signal, which the main loop reads within a second: the handler runs in the main thread
        between two of its bytecodes, so an Event.set() there deadlocks where that thread was
        interrupted inside the loop's own Event.wait holding the Event's lock (a daemon that
        logged the signal and then ran on, its shutdown never starting), and a log line can
        fail as a re-entrant write to the stream the thread was writing."""
        if signum is not None:
            self._signal = signum
            return
        self.stop_event.set()

    def _stopping(self) -> bool:
        """Whether to leave the main loop: request_stop was called, or a signal came."""
        if self._signal is not None and not self.stop_event.is_set():
            log.info("signal %s: shutting down", signal.Signals(self._signal).name)
            self.stop_event.set()
        return self.stop_event.is_set()

    def run(self, *, install_signals: bool = True) -> int:
        if install_signals:
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
        dc = self.dc
        unit = self.config.fusion.unit_id
        site_name = self.config.site.name
        pipeline = Pipeline(self.rig, self.config, site_origin=self.config.site.origin,
                            measure_workers=dc.measure_workers,
                            split_windows=dc.split_windows, detect_here=False)
        self.worker = PipelineWorker(
            pipeline,
            self.queue,
            self.out_dir,
            store_path=self.out_dir / "trees.sqlite",
            resume=dc.resume,
            outputs_period_s=dc.status.outputs_period_s,
            pose_keep_s=dc.pose_keep_s,
        )
        try:
            self.worker.start()
        except WorkerError as exc:
            raise DaemonError(f"{self.source}: {exc}") from exc
        self._join_mesh(site_name, unit)
        self._build_recorder()
        if self.recorder is not None:
            self.recorder.start()
        intake = Intake(self.queue, self.recorder)
        try:
            self._start_sources(intake)
        except BaseException:
            self._stop_sources()
            self.queue.close()
            self.worker.join(30)
            if self.recorder is not None:
                self.recorder.stop()
            self.status_pub.close()
            if self.mesh is not None:
                self.mesh.close()
            raise
        names = ", ".join(type(s).__name__ for s in self.sources) or "none"
        log.info("edge %s running: unit=%s site=%s sources: %s; outputs in %s", __version__,
                 unit, site_name, names, self.out_dir)
        self.notifier.ready(f"running: {names}")
        try:
            self._loop()
        finally:  # whatever ends the loop, the map and the outputs are written
            rc = self._shutdown()
        return rc

    def _join_mesh(self, site_name: str, unit: str) -> None:
        """The mesh node (tree summaries + status) when ``[daemon.mesh]`` names a Zenoh config
        file and ``[site] origin`` is set (every unit must share one frame); else, with the mesh
        enabled, status only, from a Zenoh session of its own."""
        mc = self.dc.mesh
        if not mc.enabled:
            return
        origin = self.config.site.origin
        if mc.zenoh_config and origin is not None:
            from edge.mesh import MeshNode

            self.mesh = MeshNode(mc.zenoh_config, site_name, unit, origin, self.config.mesh,
                                 overrides=(("scouting/multicast/enabled", "false"),))
            self.worker.mesh = self.mesh
            self.status_pub = MeshStatus(self.mesh)
            log.info("mesh: unit %s in site %s (%s)", unit, site_name, mc.zenoh_config)
            return
        if mc.zenoh_config:
            log.warning("mesh: tree summaries need [site] origin (shared by every unit); "
                        "publishing status only")
        self.status_pub = ZenohStatus(mc, site=site_name, unit=unit, source=self.source)

    def _loop(self) -> None:
        dc = self.dc
        wd = watchdog_interval_s()
        now = time.monotonic()
        next_status = now + dc.status.period_s
        next_wd = now if wd else float("inf")
        while not self._stopping():
            timeout = max(0.0, min(next_status, next_wd) - time.monotonic())
            if self.stop_event.wait(min(timeout, 1.0)) or self._stopping():
                break
            now = time.monotonic()
            if not self.worker.alive:
                log.error("the pipeline thread ended unexpectedly: shutting down")
                break
            if now >= next_wd:
                stalled = now - self.worker.heartbeat > dc.status.stall_s and len(self.queue) > 0
                if stalled:
                    log.error("pipeline stalled for %.0f s with %d messages waiting: no watchdog "
                              "ping", now - self.worker.heartbeat, len(self.queue))
                else:
                    self.notifier.watchdog()
                next_wd = now + (wd or 1.0)
            if now >= next_status:
                try:
                    self._status(state="running")
                except Exception:  # a status that cannot be built or sent costs that status
                    log.exception("status failed")
                next_status = now + dc.status.period_s

    def _shutdown(self) -> int:
        t0 = time.monotonic()
        threads = thread_cpu_s()  # before the threads end
        self.notifier.stopping("flushing: draining queues, writing the map and the outputs")
        self._stop_sources()
        self.worker.drain_deadline = time.monotonic() + self.dc.shutdown_drain_s
        self.queue.close()
        if not self.worker.join(self.dc.shutdown_drain_s + 60.0):
            log.error("the pipeline thread did not finish within 120 s")
        if self.recorder is not None:
            self.recorder.stop()
        status = self._status(state="stopped")
        status["thread_cpu_s"] = threads
        status["shutdown_s"] = round(time.monotonic() - t0, 3)
        write_text_atomic(self.out_dir / "daemon.json", json.dumps(status, indent=2) + "\n")
        self.status_pub.close()
        if self.mesh is not None:
            status["mesh"] = self.mesh.stats()
            write_text_atomic(self.out_dir / "daemon.json",
                              json.dumps(status, indent=2, default=str) + "\n")
            self.mesh.close()
        self.notifier.close()
        log.info("stopped after %.1f s of shutdown", status["shutdown_s"])
        return 1 if self.worker.error is not None else 0

    # ------------------------------------------------------------------------------ status
    def status(self, state: str) -> dict[str, Any]:
        """One status record (JSON-able): rates (messages/s since the last call), drops, queue
        depths, CPU (% of one core), RSS (KiB), pipeline progress and latency."""
        now = time.monotonic()
        last_t, last_counts = self._last_rates
        received = Counter({k: self.queue.pushed[k] + self.queue.dropped[k] for k in _KINDS})
        dt = max(now - last_t, 1e-9)
        rates = {k: round((received[k] - last_counts[k]) / dt, 1) for k in _KINDS}
        self._last_rates = (now, received)
        drops: dict[str, Any] = {f"queue_{k}": self.queue.dropped[k] for k in _KINDS}
        sources: dict[str, Any] = {}
        for src in self.sources:
            name = type(src).__name__
            if name == "VelodyneUdpSource":
                src.refresh_drops()
                c = src.counters
                drops["lidar_kernel"] = c.kernel_drops
                drops["lidar_missing_packets"] = c.missing_packets
                sources["lidar"] = c.as_dict()
            elif name == "SerialSource":
                sources[src.port] = dict(src.counters) | {"connected": src.connected}
            elif name in ("OakSource", "RecordedCamera"):
                drops["camera_device"] = getattr(src, "frames_dropped", 0)
                sources["camera"] = {"pushed": src.frames_pushed, "failed": src.frames_failed,
                                     "running": src.running}
        out: dict[str, Any] = {
            "state": state,
            "unit": self.config.fusion.unit_id,
            "site": self.config.site.name,
            "t_ns": time.time_ns(),
            "uptime_s": round(now - self.start_mono, 1),
            "rates_hz": rates,
            "received": dict(received),
            "drops": drops,
            "queue_depth": {"pipeline": len(self.queue), "pipeline_peak": self.queue.peak_depth},
            "cpu_percent": round(self.cpu.percent(), 1),
            "cpu_total_s": round(self.cpu.total_s(), 2),
            **self._memory(),
            "pipeline": dict(self.worker.snapshot),
            "sources": sources,
            "thread_cpu_s": thread_cpu_s(),
        }
        if self.recorder is not None:
            out["recording"] = self.recorder.stats()
            out["queue_depth"]["recorder"] = out["recording"]["queue_depth"]
        return out

    def _memory(self) -> dict[str, int]:
        """memory_kib() (edge.daemon.procstats), with ``peak_pss_kib``: the largest PSS of this
        process and its worker together over the status samples."""
        mem = memory_kib()
        if "pss_kib" in mem:
            self.peak_pss_kib = max(self.peak_pss_kib, mem["pss_kib"])
            mem["peak_pss_kib"] = self.peak_pss_kib
        return mem

    def _status(self, state: str) -> dict[str, Any]:
        s = self.status(state)
        pipe = s.get("pipeline", {})
        lat = pipe.get("latency_ms", {}).get("sensor_to_map", {})
        rec = s.get("recording", {})
        log.info("status %s", logfmt({
            "state": state,
            "uptime_s": s["uptime_s"],
            "lidar_hz": s["rates_hz"]["lidar"],
            "nmea_hz": s["rates_hz"]["nmea"],
            "xbus_hz": s["rates_hz"]["xbus"],
            "camera_hz": s["rates_hz"]["camera"],
            "drops": sum(v for k, v in s["drops"].items()
                         if k.startswith("queue_") or k == "lidar_kernel"),
            "lidar_gap_packets": s["drops"].get("lidar_missing_packets"),
            "queue": s["queue_depth"]["pipeline"],
            "trees": pipe.get("trees"),
            "obs": pipe.get("observations"),
            "lat_p50_ms": lat.get("p50"),
            "lat_p99_ms": lat.get("p99"),
            "cpu_pct": s["cpu_percent"],
            "rss_mib": round(s.get("rss_kib", 0) / 1024, 1),
            "children_rss_mib": round(s.get("children_rss_kib", 0) / 1024, 1),
            "pss_mib": round(s.get("pss_kib", 0) / 1024, 1),
            "recording": rec.get("file") or ("off" if self.recorder is None else "stopped"),
        }))
        self.status_pub.publish(s)
        write_text_atomic(self.out_dir / "status.json", json.dumps(s, indent=2) + "\n")
        trees = pipe.get("trees")
        self.notifier.status(f"{state}: {trees} trees, lidar {s['rates_hz']['lidar']} Hz")
        return s


def run_daemon(config: EdgeConfig, source: str) -> int:
    """Build and run the daemon (what ``edge run`` calls)."""
    if config.daemon.recording.enabled and config.daemon.recording.min_free_bytes < 0:
        raise ConfigError(f"{source}: daemon.recording.min_free_bytes must be >= 0")
    daemon = Daemon(replace(config), source=source)
    return daemon.run()
