"""``edge run`` end to end: the daemon as a subprocess, the simulated rig on loopback.

The rig (tests/live_rig.py) plays a recording onto real wires at its real rate, re-timed to
now: Velodyne packets as UDP datagrams to 127.0.0.1, NMEA and Xbus into real pty pairs; the
daemon plays the same recording's camera frames itself (``camera = "recording"``). The daemon
runs under a fake service manager (``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` on a real AF_UNIX
socket) and publishes status over a real Zenoh session to the test.

After the drive (``EDGE_LIVE_SECONDS``, default 60) the daemon gets SIGTERM; its inventory must
match the replay of the same data within the sigmas (``edge replay --expect``'s comparison), every
LiDAR packet sent must be accounted for (processed, or counted as dropped), and the recording it
wrote must hold every packet it received. The latency (sensor to map update, p50/p99), peak RSS
and CPU are written to ``live_figures.json`` (path printed; also to ``$EDGE_LIVE_FIGURES``).

The recording: ``$EDGE_LIVE_RECORDING`` (any edge recording with an embedded rig, e.g. one from
``edge simulate``), else one simulated here (camera at 2 fps to keep the simulation short). The
camera path (``[camera] enabled``: the ONNX detector in the daemon's window worker) runs in both
the daemon and the replay where the recording has camera frames (``EDGE_LIVE_CAMERA_PATH=off``:
never; the frames are then only received, counted and recorded).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge.errors import InputError
from edge.outputs.compare import compare_inventories
from edge.outputs.inventory import read_inventory, rows_from_trees
from edge.pipeline.camera import CameraPathConfig
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import check_camera_channel, rig_of
from edge.recording.replay import iter_raw

sys.path.insert(0, str(Path(__file__).parent))
from live_rig import (
    NS_PER_S,
    LiveRig,
    PtyPort,
    RigTargets,
    load_messages,
    play,
    shift_to_start_at,
)

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]
SECONDS = float(os.environ.get("EDGE_LIVE_SECONDS", "60"))
START_MARGIN_S = 20.0  # the daemon must be READY before the rig's first message
GUARD_S = 120.0  # upper bound on waits, so a hung daemon fails instead of hanging CI


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    given = os.environ.get("EDGE_LIVE_RECORDING")
    if given:
        return Path(given)
    from edge.sim.run import SimConfig, simulate

    out = tmp_path_factory.mktemp("live_sim")
    result = simulate(out, SimConfig(seed=11, seconds=SECONDS + 2, fps=2.0, labels=False))
    return result.recording


class FakeServiceManager:
    """The receiving end of sd_notify: an AF_UNIX datagram socket; keeps every datagram."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                text = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append(text)
            if "READY=1" in text.splitlines():
                self.ready.set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


class ZenohListener:
    """A Zenoh peer listening on 127.0.0.1 that the daemon connects to; keeps the status
    samples (JSON) of ``forest/<site>/<unit>/status`` and the summary payloads."""

    def __init__(self, port: int, site: str, unit: str) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        self.session = zenoh.open(conf)
        self.status: list[dict] = []
        self.summaries: list[bytes] = []
        self.subs = [
            self.session.declare_subscriber(f"forest/{site}/{unit}/status", self._on_status),
            self.session.declare_subscriber(f"forest/{site}/{unit}/summary", self._on_summary),
        ]

    def _on_status(self, sample) -> None:
        self.status.append(json.loads(sample.payload.to_bytes()))

    def _on_summary(self, sample) -> None:
        self.summaries.append(sample.payload.to_bytes())

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def _zenoh_file(path: Path, port: int) -> Path:
    path.write_text(json.dumps({
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }))
    return path


def _config(out: Path, rig: Path, dp: int, pp: int, gnss: PtyPort, imu: PtyPort, *,
            camera: Path | None, delay_s: int, mesh: str = "", origin=None,
            camera_path: bool = False) -> Path:
    text = f"""
[camera]
enabled = {"true" if camera_path else "false"}
[site]
name = "live"
{f"origin = {list(origin)}" if origin is not None else ""}
[fusion]
unit_id = "unitA"
[daemon]
rig = "{rig}"
output_dir = "{out}"
[daemon.lidar]
host = "127.0.0.1"
data_port = {dp}
position_port = {pp}
[daemon.gnss]
port = "{gnss.path}"
[daemon.imu]
port = "{imu.path}"
[daemon.camera]
source = "{"recording" if camera else "none"}"
{f'recording = "{camera}"' if camera else ""}
recording_delay_s = {delay_s}
[daemon.status]
period_s = 2.0
outputs_period_s = 10.0
[daemon.recording]
max_file_bytes = 4000000
min_free_bytes = 0
{mesh}
"""
    path = out / "edge.toml"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _start(config: Path, log: Path, notify: Path | None, watchdog_usec: int = 0):
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    if notify is not None:
        env["NOTIFY_SOCKET"] = str(notify)
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    f = log.open("w")
    return subprocess.Popen(
        [sys.executable, "-m", "edge.cli.main", "run", "--config", str(config)],
        cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT,
    )


def _camera_path(recording: Path) -> bool:
    """Whether the camera path runs: where the recording has camera frames, unless
    ``EDGE_LIVE_CAMERA_PATH=off``."""
    if os.environ.get("EDGE_LIVE_CAMERA_PATH", "on") == "off":
        return False
    try:
        check_camera_channel(recording)
    except InputError:
        return False
    return True


def _reference(recording: Path, seconds: float, camera_path: bool):
    """The replay of the same data: the same messages, in log-time order, into a Pipeline (the
    camera path on or off); returns the inventory rows and the site origin (the first fix)."""
    rig = rig_of(recording)
    pipeline = Pipeline(rig, EdgeConfig(camera=CameraPathConfig(enabled=camera_path)))
    first = None
    for msg in iter_raw(recording):
        first = msg.host_ns if first is None else first
        if msg.host_ns - first > seconds * NS_PER_S:
            break
        pipeline.push(msg)
    pipeline.finish()
    return rows_from_trees(pipeline.tree_map.trees(), pipeline.site.origin), pipeline.site.origin


def test_live_daemon_matches_the_replay(recording, tmp_path):
    rig_toml = tmp_path / "rig.toml"
    rig_toml.write_text(rig_of(recording).to_toml())
    camera_path = _camera_path(recording)
    reference, origin = _reference(recording, SECONDS, camera_path)
    messages = load_messages(recording, SECONDS)
    gnss, imu = PtyPort(), PtyPort()
    dp, pp, zp = _free_port(), _free_port(), _free_port(socket.SOCK_STREAM)
    zenoh_file = _zenoh_file(tmp_path / "peer.json5", zp)
    shift = shift_to_start_at(messages, time.time_ns() + int(START_MARGIN_S * NS_PER_S))
    out = tmp_path / "out"
    mesh = f'[daemon.mesh]\nenabled = true\nzenoh_config = "{zenoh_file}"\n'
    config = _config(out, rig_toml, dp, pp, gnss, imu, camera=recording,
                     delay_s=shift // NS_PER_S, mesh=mesh, origin=origin,
                     camera_path=camera_path)
    manager = FakeServiceManager(tmp_path / "notify.sock")
    listener = ZenohListener(zp, "live", "unitA")
    log = tmp_path / "daemon.log"
    proc = _start(config, log, manager.path, watchdog_usec=2_000_000)
    rig = LiveRig(RigTargets("127.0.0.1", dp, pp, gnss, imu), shift)
    try:
        assert manager.ready.wait(START_MARGIN_S), "daemon not READY in time:\n" + log.read_text()
        assert proc.poll() is None
        schedule = play(messages, rig)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        rig.close()
        manager.close()
        listener.close()
        gnss.close()
        imu.close()
    text = log.read_text()
    assert rc == 0, text

    # the service-manager protocol: READY, watchdog pings while running, STOPPING at the end
    flat = [line for m in manager.messages for line in m.splitlines()]
    assert flat.index("READY=1") < flat.index("STOPPING=1")
    assert flat.count("WATCHDOG=1") >= SECONDS / 2 * 0.5

    # status: logged, published through the mesh node while running, final in daemon.json;
    # tree summaries published to the mesh
    assert "status state=running" in text and "signal SIGTERM" in text
    # the outputs rewritten while running, every outputs_period_s (10 s) of the drive
    periodic = [line for line in text.splitlines() if "outputs:" in line and "(final)" not in line]
    assert len(periodic) >= SECONDS / 10 - 2, periodic
    running = [s["daemon"] for s in listener.status if s.get("daemon", {}).get("state")]
    assert running and max(s["rates_hz"]["lidar"] for s in running) > 500
    assert listener.summaries, "no tree summary reached the listener"
    status = json.loads((out / "daemon.json").read_text())
    assert status["mesh"]["messages_sent"] > 0
    assert (out / "consensus.csv").is_file()

    # every LiDAR packet sent is either received or counted as a kernel drop; every received one
    # is processed or counted as a queue drop; and recorded
    lidar = status["sources"]["lidar"]
    sent_data = sum(1 for m in messages if type(m).__name__ == "LidarPacket" and m.port == 2368)
    assert lidar["received_data"] + lidar["kernel_drops_data"] == sent_data
    received = status["received"]["lidar"]
    processed = status["pipeline"]["processed"]["LidarPacket"]
    assert processed + status["drops"]["queue_lidar"] == received
    assert status["pipeline"]["not_processed_at_shutdown"] == 0
    rec = status["recording"]
    assert rec["files"] >= 2 and rec["not_recorded"] == 0  # rotated at 4 MB
    files = sorted((out / "recordings").glob("*.mcap"))
    recorded = sum(1 for f in files for m in iter_raw(f) if type(m).__name__ == "LidarPacket")
    assert recorded == received

    # the inventory matches the replay of the same data within the sigmas
    live = read_inventory(out / "inventory.csv")
    diff = compare_inventories(reference, live, 1.0)
    assert len(reference) > 5
    assert not diff.regressed, diff.format()

    lat = status["pipeline"]["latency_ms"]
    report = json.loads((out / "report.json").read_text())
    figures = {
        "seconds": SECONDS,
        "recording": str(recording),
        "camera_path": camera_path,
        "trees_live": len(live),
        "trees_replay": len(reference),
        "matched": diff.matched,
        "sensor_to_map_ms": lat["sensor_to_map"],
        "sensor_to_summary_ms": lat["sensor_to_summary"],
        "summaries_received": len(listener.summaries),
        "trigger_to_map_ms": lat["trigger"],
        "peak_rss_mib": round(status.get("peak_rss_kib", 0) / 1024, 1),
        "cpu_total_s": status["cpu_total_s"],
        "camera_frames": status["received"]["camera"],
        "lidar_packets": received,
        "drops": status["drops"],
        "rig_schedule": schedule,
        "shutdown_s": status["shutdown_s"],
        "thread_cpu_s": status["thread_cpu_s"],
        "peak_pss_mib": round(status.get("peak_pss_kib", 0) / 1024, 1),
        "pipeline_timings_s": report["timings_s"],
        "window_queue": report["window_queue"],
        "loadavg_1min_at_end": os.getloadavg()[0],
    }
    path = tmp_path / "live_figures.json"
    path.write_text(json.dumps(figures, indent=2))
    if os.environ.get("EDGE_LIVE_FIGURES"):
        Path(os.environ["EDGE_LIVE_FIGURES"]).write_text(json.dumps(figures, indent=2))
    print(f"\nlive figures ({path}):\n{json.dumps(figures, indent=2)}")


def test_disk_floor_sigint_and_resume(recording, tmp_path):
    """Recording refused below the disk floor while processing goes on; SIGINT shuts down
    cleanly; a restart resumes the stored map and site origin."""
    rig_toml = tmp_path / "rig.toml"
    rig_toml.write_text(rig_of(recording).to_toml())
    messages = load_messages(recording, 12.0)
    gnss, imu = PtyPort(), PtyPort()
    dp, pp = _free_port(), _free_port()
    shift = shift_to_start_at(messages, time.time_ns() + int(START_MARGIN_S * NS_PER_S))
    out = tmp_path / "out"
    huge = 1 << 62
    zp = _free_port(socket.SOCK_STREAM)
    mesh = f'[daemon.mesh]\nenabled = true\nconnect = ["tcp/127.0.0.1:{zp}"]\n'
    config = _config(out, rig_toml, dp, pp, gnss, imu, camera=None, delay_s=0, mesh=mesh)
    config.write_text(config.read_text().replace("min_free_bytes = 0", f"min_free_bytes = {huge}"))
    manager = FakeServiceManager(tmp_path / "notify.sock")
    listener = ZenohListener(zp, "live", "unitA")
    log = tmp_path / "daemon.log"
    proc = _start(config, log, manager.path)
    rig = LiveRig(RigTargets("127.0.0.1", dp, pp, gnss, imu), shift)
    try:
        assert manager.ready.wait(START_MARGIN_S), "daemon not READY in time:\n" + log.read_text()
        play(messages, rig)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        rig.close()
        listener.close()
    text = log.read_text()
    assert rc == 0, text
    # without a mesh node (no zenoh_config, no origin): status from a plain Zenoh session
    states = [s["state"] for s in listener.status]
    assert "running" in states and states[-1] == "stopped"
    assert "recording not started" in text and "processing goes on" in text
    assert "signal SIGINT" in text
    assert not list((out / "recordings").glob("*.mcap"))
    first = read_inventory(out / "inventory.csv")
    status = json.loads((out / "daemon.json").read_text())
    assert status["pipeline"]["observations"] > 0 and status["pipeline"]["tracks"] > 0

    # restart on the same output folder, no data: the stored map and origin come back
    manager.ready.clear()
    log2 = tmp_path / "daemon2.log"
    proc = _start(config, log2, manager.path)
    try:
        assert manager.ready.wait(GUARD_S), log2.read_text()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        manager.close()
        gnss.close()
        imu.close()
    text = log2.read_text()
    assert rc == 0, text
    assert f"resumed {status['pipeline']['tracks']} tracks" in text
    again = read_inventory(out / "inventory.csv")
    assert [(r.tree_id, r.east_m, r.north_m, r.dbh_cm) for r in again] == [
        (r.tree_id, r.east_m, r.north_m, r.dbh_cm) for r in first
    ]
