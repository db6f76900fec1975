"""The ``[daemon]`` config section of ``edge run``: the live sources, queues, recording, status.

Every default is in code; a file only overrides them (strict: an unknown key is an error that
names the file and the dotted key). Times in seconds, sizes in bytes, rates in Hz.

```toml
[daemon]
rig = "/etc/edge/rig.toml"        # the vehicle's sensor geometry (CONTRACT rig.toml)
output_dir = "/var/lib/edge"      # inventory.csv, inventory.geojson, report.json, trees.sqlite

[daemon.lidar]                    # Velodyne UDP (data 2368, position 8308)
host = "0.0.0.0"

[daemon.gnss]                     # NMEA over a serial port ("" = no GNSS)
port = "/dev/gnss0"
baud = 115200

[daemon.imu]                      # Xsens Xbus over a serial port ("" = no IMU)
port = "/dev/imu0"
baud = 921600

[daemon.camera]
source = "none"                   # none | oak | recording
```
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from edge.errors import ConfigError


@dataclass(frozen=True)
class LidarSourceConfig:
    """Velodyne UDP: the local address to bind (``0.0.0.0``: every interface), the data and
    position ports (0: an ephemeral port, for tests), the socket receive buffer (bytes)."""

    enabled: bool = True
    host: str = "0.0.0.0"
    data_port: int = 2368
    position_port: int = 8308
    rcvbuf_bytes: int = 8 << 20


@dataclass(frozen=True)
class SerialPortConfig:
    """A serial device (``port`` = its path, e.g. a udev name like /dev/gnss0; "" = absent)
    at ``baud`` bits per second."""

    port: str = ""
    baud: int = 115200


@dataclass(frozen=True)
class CameraSourceConfig:
    """The camera: ``none``; ``oak`` (a Luxonis OAK via depthai: ``width`` x ``height`` at
    ``fps``, JPEG ``jpeg_quality``; without a device the daemon logs one line and goes on
    LiDAR-only); or ``recording``: the frames of the MCAP file ``recording`` played at their
    recorded rate through the same interface, for a box without a camera.

    ``recording_delay_s``: unset, the frames are re-stamped so that the first one is "now" (host
    and sensor stamps move together); set, each frame is delivered at its recorded host time plus
    this delay and its sensor stamp moved by it (the simulated rig re-times the other streams of
    the same recording by the same delay, so the streams stay in step)."""

    source: Literal["none", "oak", "recording"] = "none"
    width: int = 1280
    height: int = 800
    fps: float = 10.0
    jpeg_quality: int = 90
    device_id: str = ""
    recording: str = ""
    recording_delay_s: float | None = None


@dataclass(frozen=True)
class QueueConfig:
    """Bounds of the queue between the drivers and the pipeline thread, in messages per kind.

    Policies when a bound is reached: ``lidar``: the arriving packet is dropped and counted
    (``dropped.lidar``, a WARNING at most every 10 s) - never silently; ``camera``: the newest
    frame wins (the oldest waiting frame is dropped, counted); ``nmea``/``xbus``: dropped and
    counted. ``recorder``: the recorder thread's queue (all kinds); when full, messages are not
    recorded (counted) but still processed."""

    lidar: int = 20000
    camera: int = 2
    nmea: int = 2000
    xbus: int = 4000
    recorder: int = 40000


@dataclass(frozen=True)
class DaemonRecordingConfig:
    """Raw recording of every stream (MCAP, see ``[recording]`` for chunking/compression).

    Files ``<dir>/edge_<UTC start>_<n>.mcap`` rotate once one reaches ``max_file_bytes``.
    Below ``min_free_bytes`` free on the file system recording stops (ERROR logged, processing
    goes on); it resumes in a new file once the free space is back above the floor plus
    ``resume_margin_bytes`` (INFO logged). ``dir`` "" means ``<output_dir>/recordings``."""

    enabled: bool = True
    dir: str = ""
    max_file_bytes: int = 1 << 30
    min_free_bytes: int = 2 << 30
    resume_margin_bytes: int = 256 << 20
    disk_check_s: float = 2.0


@dataclass(frozen=True)
class StatusConfig:
    """``period_s``: how often status (rates, drops, queue depths, CPU, RSS, latency) is logged
    and published; ``outputs_period_s``: how often inventory.csv/geojson and the tree store are
    written while running (also at shutdown); ``stall_s``: the pipeline thread is considered
    stuck (no watchdog ping) after this long without progress while messages wait."""

    period_s: float = 10.0
    outputs_period_s: float = 30.0
    stall_s: float = 20.0


@dataclass(frozen=True)
class DaemonMeshConfig:
    """Status over Zenoh on ``forest/<site.name>/<fusion.unit_id>/status``. ``zenoh_config``:
    a Zenoh JSON5 config file (multicast scouting is forced off); else ``connect``/``listen``
    endpoints such as ``tcp/127.0.0.1:7447``. ``enabled = false``: no Zenoh at all."""

    enabled: bool = False
    zenoh_config: str = ""
    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()


@dataclass(frozen=True)
class DaemonConfig:
    """The live daemon (``edge run``). ``rig``: the rig.toml path (required by ``edge run``);
    ``output_dir``: where outputs, the tree store and (by default) the recordings go;
    ``resume``: load the tree store and site origin left by an earlier run of the same box;
    ``shutdown_drain_s``: at SIGTERM the pipeline processes what is queued for at most this long
    (what is left is counted and logged, and is in the recording), then the map and the outputs
    are written: keep it well below the unit's ``TimeoutStopSec``; ``measure_workers``: worker
    processes for each window's stem finding, camera association and breast-height measurement
    (0: in the pipeline thread; 1 puts them on a second core, the map is the same; with
    workers, the camera frames are detected in them only, so the daemon holds one detector);
    ``split_windows``: a window that finds the workers idle is measured in parts at once, one in
    the pipeline thread and one per worker (lower latency, the same map; see
    edge.pipeline.Pipeline);
    ``pose_keep_s``: pose samples older than this before the newest measurement window are
    forgotten, so memory stays flat on a long drive."""

    rig: str = ""
    output_dir: str = "/var/lib/edge"
    resume: bool = True
    shutdown_drain_s: float = 45.0
    measure_workers: int = 1
    split_windows: bool = True
    pose_keep_s: float = 30.0
    lidar: LidarSourceConfig = field(default_factory=LidarSourceConfig)
    gnss: SerialPortConfig = field(default_factory=SerialPortConfig)
    imu: SerialPortConfig = field(default_factory=lambda: SerialPortConfig(baud=921600))
    camera: CameraSourceConfig = field(default_factory=CameraSourceConfig)
    queues: QueueConfig = field(default_factory=QueueConfig)
    recording: DaemonRecordingConfig = field(default_factory=DaemonRecordingConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    mesh: DaemonMeshConfig = field(default_factory=DaemonMeshConfig)


def check_daemon_config(cfg: DaemonConfig, source: str) -> None:
    """What the types cannot say; ConfigError naming ``source`` and the key."""
    if not cfg.rig:
        raise ConfigError(f"{source}: 'daemon.rig' is required by edge run (path to rig.toml)")
    for name in ("lidar", "camera", "nmea", "xbus", "recorder"):
        if getattr(cfg.queues, name) < 1:
            raise ConfigError(f"{source}: 'daemon.queues.{name}' must be >= 1")
    if cfg.camera.source == "recording" and not cfg.camera.recording:
        raise ConfigError(
            f"{source}: 'daemon.camera.recording' must name an MCAP file when "
            "daemon.camera.source = \"recording\""
        )
    if cfg.measure_workers < 0:
        raise ConfigError(f"{source}: 'daemon.measure_workers' must be >= 0")
    if cfg.pose_keep_s < 5.0:
        raise ConfigError(f"{source}: 'daemon.pose_keep_s' must be >= 5 (windows and camera "
                          "frames query the pose seconds back)")
    if cfg.status.period_s <= 0 or cfg.status.outputs_period_s <= 0:
        raise ConfigError(f"{source}: 'daemon.status' periods must be > 0")
    if cfg.recording.max_file_bytes < 1 << 16:
        raise ConfigError(f"{source}: 'daemon.recording.max_file_bytes' must be >= 65536")
