"""The simulation run: build the scene and the sensors, step through time in chunks and push
every message, in host-time order, into the Recorder; then write truth.csv and rig.toml.

``simulate(out_dir, SimConfig(...)) -> SimResult`` is the library entry point that ``edge
simulate``, ``edge demo`` and the tests call. Every random draw comes from a Generator seeded by
(seed, purpose, lane): the forest depends on the seed alone, each lane's noise on the lane too,
and the same arguments give a byte-identical recording.
"""

from __future__ import annotations

import datetime as dt
import heapq
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from drivers.messages import CameraFrame, LidarPacket, NmeaSentence, RawMessage, XbusMessage
from edge.errors import ConfigError, InputError
from edge.rig import LidarRig, Rig, parse_rig, rotation_rpy_deg
from edge.sim.gnss import GNSS_MODES, GnssSimulator
from edge.sim.imu import ImuSimulator
from edge.sim.lidar import LidarParams, LidarSimulator
from edge.sim.rigdefaults import DEFAULT_RIG_TOML
from edge.sim.scene import DEFAULT_N_TREES, Scene, make_scene
from edge.sim.seeding import generator
from edge.sim.trajectory import SpeedProfile, Trajectory
from edge.sim.truth import write_truth_csv

DEFAULT_START_NS = int(dt.datetime(2026, 6, 1, 9, 0, 0, tzinfo=dt.UTC).timestamp()) * 10**9
CHUNK_NS = 1_000_000_000
log = logging.getLogger(__name__)
GnssModeName = Literal["rtk-fixed", "rtk-float", "single"]


@dataclass(frozen=True)
class SimConfig:
    """What to simulate. Times in seconds (``start_ns``: UTC ns of t = 0), lengths in metres.

    ``lidar``/``gnss``/``imu``/``camera`` switch the sensors; ``labels`` writes DIR/labels/ (and
    ``save_images`` DIR/images/) when the camera is on; ``rig_toml`` replaces the default rig
    (its [lidar] must be a VLP-16); ``heading_bias_deg`` fixes the HDT bias (None: drawn).
    ``calibration_error`` mounts the LiDAR off its rig.toml pose by an error drawn from the
    rig's own ``sigma_xyz_m`` / ``sigma_rpy_deg`` (the recording's rig keeps the nominal pose,
    as a real rig's calibration file does), so that the budget's extrinsic term has an error
    to cover; off, the LiDAR sits exactly where the rig says.
    """

    seed: int = 0
    seconds: float = 60.0
    n_trees: int = DEFAULT_N_TREES
    lane: int = 0
    n_lanes: int = 2
    gnss_mode: GnssModeName = "rtk-fixed"
    lidar: bool = True
    gnss: bool = True
    imu: bool = True
    camera: bool = True
    fps: float = 10.0
    labels: bool = True
    save_images: bool = False
    start_ns: int = DEFAULT_START_NS
    rig_toml: str | None = None
    rig_source: str = "rig.toml"  # names the rig in error messages
    rpm: float = 600.0
    range_sigma_m: float | None = None  # None: the rig's (or datasheet) value
    dropout_prob: float = 0.01
    mixed_pixels: bool = True
    return_mode: Literal["strongest", "last", "dual"] = "strongest"
    heading_bias_deg: float | None = None
    gnss_claims: GnssModeName | None = None  # the fix type the NMEA states (None: gnss_mode)
    gnss_hz: float = 10.0  # epochs per second (GGA, RMC, GST, HDT and VTG each)
    stops: bool = True
    dbh_mean_cm: float = 28.0
    dbh_sd_cm: float = 12.0
    tall_undergrowth_fraction: float = 0.3
    max_lean_deg: float = 5.0
    calibration_error: bool = False
    progress: bool = False


@dataclass
class SimResult:
    """What a run wrote: paths, message counts by kind, the scene, and timing figures (s)."""

    out_dir: Path
    recording: Path
    truth_csv: Path
    rig_toml: Path
    labels_dir: Path | None
    counts: dict[str, int] = field(default_factory=dict)
    n_trees: int = 0
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    stage_cpu_seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: float = 0.0
    scene: Scene | None = None


def _validate(cfg: SimConfig) -> None:
    if cfg.seconds <= 0:
        raise InputError(f"--seconds must be > 0, got {cfg.seconds}")
    if cfg.seed < 0:
        raise InputError(f"--seed must be >= 0, got {cfg.seed}")
    if not 0 <= cfg.max_lean_deg <= 30:
        raise InputError(f"--max-lean-deg must be within 0-30, got {cfg.max_lean_deg}")
    if cfg.n_trees < 0:
        raise InputError(f"--trees must be >= 0, got {cfg.n_trees}")
    if not 0 <= cfg.lane < cfg.n_lanes:
        raise InputError(
            f"--lane {cfg.lane} does not exist: the plot has lanes 0..{cfg.n_lanes - 1}"
        )
    if not 0.5 <= cfg.gnss_hz <= 20.0:
        raise InputError(f"--gnss-hz must be within 0.5-20, got {cfg.gnss_hz:g}")
    for flag, name in (("--gnss", cfg.gnss_mode), ("--gnss-claims", cfg.gnss_claims)):
        if name is not None and name not in GNSS_MODES:
            raise InputError(f"{flag} {name!r} unknown; use one of {', '.join(GNSS_MODES)}")
    if cfg.return_mode not in ("strongest", "last", "dual"):
        raise InputError(f"return mode {cfg.return_mode!r} unknown; use strongest, last or dual")
    if not 300.0 <= cfg.rpm <= 1200.0:
        raise InputError(f"rpm {cfg.rpm:g} is outside the VLP-16's 300..1200")
    if cfg.fps <= 0:
        raise InputError(f"--fps must be > 0, got {cfg.fps}")


def _miscalibrated(lidar: LidarRig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(R_base_lidar, xyz m) of a LiDAR mounted off its stated pose by an error drawn from its
    stated 1-sigmas (SimConfig.calibration_error)."""
    rpy = np.asarray(lidar.rpy_deg, float) + rng.normal(0.0, lidar.sigma_rpy_deg)
    xyz = np.asarray(lidar.xyz, float) + rng.normal(0.0, lidar.sigma_xyz_m)
    return rotation_rpy_deg(tuple(rpy)), xyz


def _kind(msg: RawMessage) -> str:
    if isinstance(msg, LidarPacket):
        return "lidar_data" if msg.port == 2368 else "lidar_position"
    if isinstance(msg, NmeaSentence):
        return "nmea"
    if isinstance(msg, XbusMessage):
        return "xbus"
    if isinstance(msg, CameraFrame):
        return "camera"
    return type(msg).__name__


class _Sensors:
    """The sensor simulators of one run, built from the config and the rig."""

    def __init__(self, cfg: SimConfig, rig: Rig, scene: Scene, traj: Trajectory,
                 out_dir: Path) -> None:
        s, lane = cfg.seed, cfg.lane
        self.emit_nmea = cfg.gnss  # the GNSS model also feeds the LiDAR's position packets
        self.gnss = self.lidar = self.imu = self.camera = None
        self.labels = None
        if cfg.gnss or cfg.lidar:
            if rig.gnss is None and cfg.gnss:
                raise ConfigError(
                    "rig.toml has no [gnss] section: the simulator needs the antenna lever arm"
                )
            lever = np.asarray(rig.gnss.xyz if rig.gnss else (0.0, 0.0, 1.5))
            self.gnss = GnssSimulator(
                traj, scene.origin_llh, lever, cfg.start_ns, cfg.seconds,
                generator(s, "gnss", lane), mode=cfg.gnss_mode, claims=cfg.gnss_claims,
                rate_hz=cfg.gnss_hz,
                heading_sigma_deg=rig.gnss.heading_sigma_deg if rig.gnss else 0.2,
                heading_bias_deg=cfg.heading_bias_deg,
            )
        if cfg.lidar:
            if rig.lidar.model != "VLP-16":
                raise ConfigError(f"the simulator models a VLP-16, the rig says {rig.lidar.model}")
            sigma = cfg.range_sigma_m
            if sigma is None:
                sigma = rig.lidar.effective_range_sigma_m
            params = LidarParams(rpm=cfg.rpm, range_sigma_m=sigma, dropout_prob=cfg.dropout_prob,
                                 mixed_pixels=cfg.mixed_pixels, return_mode=cfg.return_mode)
            mount_R, mount_xyz = rig.lidar.rotation(), np.asarray(rig.lidar.xyz, float)
            if cfg.calibration_error:
                mount_R, mount_xyz = _miscalibrated(rig.lidar, generator(s, "calibration", lane))
            self.lidar = LidarSimulator(
                scene, traj, mount_R, mount_xyz, cfg.start_ns,
                generator(s, "lidar", lane), params,
                rmc_at=self.gnss.rmc_at if self.gnss else None,
            )
        if cfg.imu and rig.imu is not None:
            self.imu = ImuSimulator(traj, np.asarray(rig.imu.xyz), rig.imu.rotation(),
                                    cfg.start_ns, cfg.seconds, generator(s, "imu", lane))
        if cfg.imu and rig.imu is None:
            log.warning("rig.toml has no [imu]: simulating without the IMU")
        if cfg.camera and rig.camera is None:
            log.warning("rig.toml has no [camera]: simulating without the camera")
        if cfg.camera and rig.camera is not None:
            from edge.sim.camera import CameraRenderer, RenderStyle
            from edge.sim.camerafeed import CameraFeed

            calib = rig.camera.calibration()
            style = RenderStyle.random(generator(s, "camera.style", lane))
            renderer = CameraRenderer(scene, calib, style=style, seed=s)
            if cfg.labels:
                from edge.sim.labels import LabelWriter

                self.labels = LabelWriter(out_dir, save_images=cfg.save_images)
            self.camera = CameraFeed(
                traj, renderer, calib, np.asarray(rig.camera.xyz), rig.camera.rotation(),
                cfg.start_ns, cfg.seconds, generator(s, "camera", lane), fps=cfg.fps,
                labels=self.labels,
            )

    def chunk(self, t0: int, t1: int, timing: dict[str, float],
              cpu: dict[str, float]) -> list[RawMessage]:
        """Every message acquired in [t0, t1) ns after the start; adds wall seconds per sensor
        to ``timing`` and CPU seconds (this process) to ``cpu``."""
        msgs: list[RawMessage] = []

        def timed(name: str, produce) -> None:
            w, c = time.perf_counter(), time.process_time()
            msgs.extend(produce())
            timing[name] = timing.get(name, 0.0) + time.perf_counter() - w
            cpu[name] = cpu.get(name, 0.0) + time.process_time() - c

        if self.lidar is not None:
            lidar = self.lidar
            timed("lidar", lambda: lidar.data_packets(t0, t1) + lidar.position_packets(t0, t1))
        if self.gnss is not None and self.emit_nmea:
            gnss = self.gnss
            timed("gnss", lambda: gnss.sentences(t0, t1))
        if self.imu is not None:
            imu = self.imu
            timed("imu", lambda: imu.messages(t0, t1))
        if self.camera is not None:
            camera = self.camera
            timed("camera", lambda: camera.frames(t0, t1))
        return msgs


def simulate(out_dir: str | Path, config: SimConfig | None = None) -> SimResult:
    """Run one simulation into ``out_dir`` (created): recording.mcap, truth.csv, rig.toml and,
    with the camera and labels on, labels/. Raises InputError / ConfigError for bad settings."""
    from edge.recording import Recorder

    cfg = config or SimConfig()
    _validate(cfg)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig_text = cfg.rig_toml if cfg.rig_toml is not None else DEFAULT_RIG_TOML
    rig = parse_rig(rig_text, source=cfg.rig_source)
    timing: dict[str, float] = {}
    cpu: dict[str, float] = {}
    w, c = time.perf_counter(), time.process_time()
    scene = make_scene(
        cfg.seed, n_trees=cfg.n_trees, n_lanes=cfg.n_lanes, dbh_mean_cm=cfg.dbh_mean_cm,
        dbh_sd_cm=cfg.dbh_sd_cm, tall_undergrowth_fraction=cfg.tall_undergrowth_fraction,
        max_lean_deg=cfg.max_lean_deg,
    )
    speed = SpeedProfile() if cfg.stops else SpeedProfile(stop_every_s=0.0)
    traj = Trajectory(scene, cfg.lane, cfg.seconds, generator(cfg.seed, "trajectory", cfg.lane),
                      speed)
    sensors = _Sensors(cfg, rig, scene, traj, out)
    timing["setup"] = time.perf_counter() - w
    cpu["setup"] = time.process_time() - c

    metadata = {
        "generator": "edge.sim",
        "seed": str(cfg.seed),
        "lane": str(cfg.lane),
        "seconds": f"{cfg.seconds:g}",
        "trees": str(cfg.n_trees),
        "gnss_mode": cfg.gnss_mode,
        "gnss_claims": cfg.gnss_claims or cfg.gnss_mode,
        "start_utc": dt.datetime.fromtimestamp(cfg.start_ns / 1e9, tz=dt.UTC).isoformat(),
    }
    rec_path = out / "recording.mcap"
    counts: Counter[str] = Counter()
    total_ns = round(cfg.seconds * 1e9)
    pending: list[tuple[int, int, RawMessage]] = []
    seq = 0
    progress = _progress(cfg.progress, cfg.seconds)
    with Recorder(rec_path, rig_toml=rig_text, metadata=metadata) as rec, progress as bar:
        task = bar.add_task("simulating", total=cfg.seconds) if bar else None
        for t0 in range(0, total_ns, CHUNK_NS):
            t1 = min(t0 + CHUNK_NS, total_ns)
            for m in sensors.chunk(t0, t1, timing, cpu):
                heapq.heappush(pending, (m.host_ns, seq, m))
                seq += 1
            horizon = cfg.start_ns + t1  # every later message is acquired after this
            w, c = time.perf_counter(), time.process_time()
            while pending and pending[0][0] < horizon:
                msg = heapq.heappop(pending)[2]
                rec.push(msg)
                counts[_kind(msg)] += 1
            timing["record"] = timing.get("record", 0.0) + time.perf_counter() - w
            cpu["record"] = cpu.get("record", 0.0) + time.process_time() - c
            if bar:
                bar.update(task, completed=t1 / 1e9)
        w, c = time.perf_counter(), time.process_time()
        while pending:
            msg = heapq.heappop(pending)[2]
            rec.push(msg)
            counts[_kind(msg)] += 1
    # (closing the recorder flushes its last chunk: counted as recording)
    timing["record"] = timing.get("record", 0.0) + time.perf_counter() - w
    cpu["record"] = cpu.get("record", 0.0) + time.process_time() - c
    w, c = time.perf_counter(), time.process_time()
    if sensors.labels is not None:
        sensors.labels.close()

    path_xy = traj.path_xy(np.arange(0.0, cfg.seconds + 1e-9, 0.05))
    truth = out / "truth.csv"
    n = write_truth_csv(truth, scene, path_xy)
    rig_path = out / "rig.toml"
    rig_path.write_text(rig_text, encoding="utf-8")
    timing["finish"] = time.perf_counter() - w
    cpu["finish"] = time.process_time() - c
    if sensors.camera is not None:
        timing["camera_render"] = sensors.camera.render_s
        cpu["camera_render"] = sensors.camera.render_cpu_s
        if sensors.labels is not None:
            timing["camera_labels"] = sensors.camera.labels_s
            cpu["camera_labels"] = sensors.camera.labels_cpu_s
    return SimResult(
        out_dir=out,
        recording=rec_path,
        truth_csv=truth,
        rig_toml=rig_path,
        labels_dir=(out / "labels") if sensors.labels is not None else None,
        counts=dict(counts),
        n_trees=n,
        sim_seconds=cfg.seconds,
        wall_seconds=time.perf_counter() - wall0,
        stage_seconds=timing,
        stage_cpu_seconds=cpu,
        cpu_seconds=time.process_time() - cpu0,
        scene=scene,
    )


class _NoProgress:
    def __enter__(self):
        return None

    def __exit__(self, *exc) -> None:
        return None


def _progress(enabled: bool, seconds: float):
    if not enabled:
        return _NoProgress()
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s simulated"), TimeElapsedColumn(),
        console=Console(stderr=True), transient=False,
    )
