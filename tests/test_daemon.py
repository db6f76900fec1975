"""The daemon's parts: per-kind queue policies, the rotating recorder and its disk floor,
sd_notify over a real AF_UNIX socket, journald log lines, the [daemon] config, and the live
rig's re-timing (which the live test relies on)."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from drivers.messages import CameraFrame, LidarPacket, NmeaSentence, XbusMessage
from drivers.nmea import NmeaMessageFactory, format_sentence
from drivers.velodyne.udp import resolve_hour_ns
from drivers.xsens import (
    encode_packet_counter,
    encode_utc_time,
    mtdata2_frame,
    xbus_message,
)
from edge.config import RecordingConfig
from edge.daemon.config import DaemonRecordingConfig, check_daemon_config
from edge.daemon.logs import JournalFormatter, logfmt
from edge.daemon.queues import KindQueue, QueueClosed
from edge.daemon.recording import RotatingRecorder
from edge.daemon.systemd import Notifier, watchdog_interval_s
from edge.errors import ConfigError
from edge.pipeline.config import parse_config
from edge.recording import RecordingReader
from edge.recording.replay import iter_raw

sys.path.insert(0, str(Path(__file__).parent))
import contextlib

from live_rig import retime_lidar, retime_nmea, retime_xbus

T0 = 1_780_000_000 * 10**9  # 2026-05-28, int64 ns UTC


def lidar(i: int, port: int = 2368) -> LidarPacket:
    data = bytearray(1206 if port == 2368 else 512)
    data[1200:1204] = (i * 1327).to_bytes(4, "little") if port == 2368 else bytes(4)
    return LidarPacket(T0 + i * 1_327_000, T0 + i * 1_327_000, bytes(data), port)


def frame(i: int) -> CameraFrame:
    return CameraFrame(T0 + i, T0 + i, b"\xff\xd8" + bytes([i % 256]) * 10 + b"\xff\xd9", "jpeg")


# ------------------------------------------------------------------------------------ queues
def test_lidar_beyond_the_bound_is_dropped_and_counted(caplog):
    q = KindQueue("pipeline", {"lidar": 3, "camera": 1}, {"camera": "newest"})
    with caplog.at_level(logging.WARNING):
        accepted = [q.push(lidar(i)) for i in range(5)]
    assert accepted == [True, True, True, False, False]
    assert q.dropped["lidar"] == 2 and q.pushed["lidar"] == 3
    assert sum("dropping lidar" in r.getMessage() for r in caplog.records) == 1  # rate-limited
    got = [q.get(0).host_ns for _ in range(3)]
    assert got == [lidar(i).host_ns for i in range(3)]  # the oldest kept, in order


def test_newest_camera_frame_wins_and_other_kinds_keep_their_order():
    q = KindQueue("pipeline", {"lidar": 100, "camera": 1}, {"camera": "newest"})
    q.push(lidar(0))
    q.push(frame(1))
    q.push(lidar(1))
    q.push(frame(2))  # replaces frame 1
    q.push(frame(3))  # replaces frame 2
    out = [q.get(0) for _ in range(3)]
    assert [type(m).__name__ for m in out] == ["LidarPacket", "LidarPacket", "CameraFrame"]
    assert out[2].host_ns == frame(3).host_ns
    assert q.dropped["camera"] == 2 and q.get(0) is None


def test_closed_queue_drains_then_raises():
    q = KindQueue("pipeline", {"lidar": 10})
    q.push(lidar(0))
    q.close()
    assert not q.push(lidar(1)) and q.dropped["lidar"] == 1
    assert q.get(0).host_ns == lidar(0).host_ns
    with pytest.raises(QueueClosed):
        q.get(0)


def test_get_all_takes_every_queued_message_in_order_and_frees_the_bounds():
    q = KindQueue("recorder", {"lidar": 3})
    assert q.get_all(0) == []
    sent = [lidar(0), frame(1), lidar(1), lidar(2)]
    assert all(q.push(m) for m in sent) and not q.push(lidar(3))  # lidar at its bound
    assert q.get_all(0) == sent and len(q) == 0 and q.depths() == {}
    assert q.push(lidar(4))  # room again
    q.close()
    assert q.get_all(0) == [lidar(4)]
    with pytest.raises(QueueClosed):
        q.get_all(0)


def test_consumer_wakes_on_push_from_another_thread():
    q = KindQueue("pipeline", {"xbus": 10})
    msg = XbusMessage(T0, T0, b"\xfa")
    threading.Timer(0.05, q.push, args=(msg,)).start()
    assert q.get(timeout_s=10.0) is msg


# ------------------------------------------------------------------------------ recording
def _messages(n: int) -> list:
    out = []
    for i in range(n):
        out.append(lidar(i))
        if i % 20 == 0:
            body = f"GPGGA,{i:06d}.00,6150.0,N,02417.0,E,4,12,0.8,180.0,M,18.0,M,1.0,0000"
            out.append(NmeaSentence(T0 + i * 1_327_000 + 1, T0, format_sentence(body)[:-2]))
    return out


def _recorded(files: list[Path]) -> list:
    return [m for f in files for m in iter_raw(f)]


def test_recorder_rotates_by_size_and_every_file_is_a_complete_recording(tmp_path):
    cfg = DaemonRecordingConfig(max_file_bytes=1 << 16, min_free_bytes=0)
    mcap = RecordingConfig(chunk_bytes=1 << 14, compression="none")
    rec = RotatingRecorder(tmp_path, cfg, mcap, rig_toml="[lidar]\n", config_toml=None,
                           queue_bound=100_000)
    rec.start()
    msgs = _messages(400)
    for m in msgs:
        rec.push(m)
    rec.stop()
    assert len(rec.files) >= 3
    assert rec.counters["rotations"] == len(rec.files) - 1
    for f in rec.files:
        with RecordingReader(f) as reader:
            assert reader.prelude().attachments.get("rig.toml") == b"[lidar]\n"
        assert f.stat().st_size < (1 << 16) + (1 << 15)
    back = _recorded(rec.files)
    assert [(m.host_ns, type(m)) for m in back] == [(m.host_ns, type(m)) for m in msgs]
    assert rec.stats()["not_recorded"] == 0


def test_disk_floor_stops_recording_and_resumes_with_margin(tmp_path, caplog):
    free = {"bytes": 10 << 30}
    cfg = DaemonRecordingConfig(min_free_bytes=1 << 30, resume_margin_bytes=1 << 28,
                                disk_check_s=0.0)
    rec = RotatingRecorder(tmp_path, cfg, RecordingConfig(), rig_toml=None, config_toml=None,
                           queue_bound=100_000, free_bytes=lambda _p: free["bytes"])
    msgs = _messages(300)
    done = threading.Event()

    def feed(part, then):
        for m in part:
            rec.push(m)
        while len(rec.queue):  # let the recorder thread take them with this free space
            done.wait(0.01)
        then()

    with caplog.at_level(logging.INFO, logger="edge.daemon.recording"):
        rec.start()
        feed(msgs[:100], lambda: free.update(bytes=(1 << 30) - 1))  # below the floor
        feed(msgs[100:200], lambda: free.update(bytes=(1 << 30) + (1 << 27)))  # not enough back
        feed(msgs[200:250], lambda: free.update(bytes=(1 << 30) + (1 << 29)))  # resumes
        feed(msgs[250:], lambda: None)
        rec.stop()
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "recording stopped" in text and "processing goes on" in text
    assert "recording resumes" in text
    assert rec.counters["disk_stops"] == 1 and len(rec.files) == 2
    stats = rec.stats()
    assert stats["recorded"] + stats["not_recorded"] == len(msgs)
    assert 0 < stats["not_recorded"] < 200
    assert len(_recorded(rec.files)) == stats["recorded"]


# ------------------------------------------------------------------------------- sd_notify
def test_notifier_sends_ready_and_watchdog_datagrams(tmp_path, monkeypatch):
    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.settimeout(5.0)
    try:
        n = Notifier(str(path))
        assert n.ready("running") and n.watchdog() and n.stopping()
        got = [server.recv(4096).decode() for _ in range(3)]
        assert got == ["READY=1\nSTATUS=running", "WATCHDOG=1", "STOPPING=1"]
        n.close()
    finally:
        server.close()
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier().ready()  # not under systemd: a no-op
    monkeypatch.setenv("WATCHDOG_USEC", "30000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval_s() == 15.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert watchdog_interval_s() is None


# ------------------------------------------------------------------------------------ logs
def test_journal_lines_carry_syslog_priorities():
    fmt = JournalFormatter("%(levelname)s %(name)s: %(message)s")
    rec = logging.LogRecord("edge.daemon", logging.ERROR, __file__, 1, "disk %s", ("full",), None)
    assert fmt.format(rec) == "<3>ERROR edge.daemon: disk full"
    rec = logging.LogRecord("edge.daemon", logging.INFO, __file__, 1, "a\nb", (), None)
    assert fmt.format(rec) == "<6>INFO edge.daemon: a\n<6>b"


def test_logfmt_quotes_what_needs_it():
    line = logfmt({"a": 1, "b": 2.5, "c": "x y", "d": None, "e": 'q"'})
    assert line == 'a=1 b=2.5 c="x y" e="q\\""'


# ---------------------------------------------------------------------------------- config
def test_daemon_section_parses_and_unknown_keys_are_named():
    cfg = parse_config(
        '[daemon]\nrig = "r.toml"\n[daemon.camera]\nsource = "recording"\n'
        'recording = "c.mcap"\nrecording_delay_s = 12.0\n[daemon.mesh]\n'
        'connect = ["tcp/127.0.0.1:7447"]\n',
        "edge.toml",
    )
    assert cfg.daemon.camera.recording_delay_s == 12.0
    assert cfg.daemon.mesh.connect == ("tcp/127.0.0.1:7447",)
    check_daemon_config(cfg.daemon, "edge.toml")
    with pytest.raises(ConfigError, match=r"daemon\.queues\.lidr"):
        parse_config("[daemon.queues]\nlidr = 3\n", "edge.toml")
    with pytest.raises(ConfigError, match=r"daemon\.rig"):
        check_daemon_config(parse_config("", "edge.toml").daemon, "edge.toml")
    with pytest.raises(ConfigError, match=r"daemon\.camera\.recording"):
        bad = parse_config('[daemon]\nrig = "r"\n[daemon.camera]\nsource = "recording"\n', "e")
        check_daemon_config(bad.daemon, "e")


# ------------------------------------------------------------------------ rig re-timing
SHIFT = 200 * 86400 * 10**9 + 3 * 3600 * 10**9 + 17 * 10**9  # days, hours and seconds


def test_retimed_nmea_decodes_to_the_shifted_time_across_midnight():
    fac_old, fac_new = NmeaMessageFactory(), NmeaMessageFactory()
    rmc = format_sentence("GPRMC,235959.50,A,6150.0,N,02417.0,E,0.1,88.0,010626,,,R")[:-2]
    gga = format_sentence("GPGGA,235959.50,6150.0,N,02417.0,E,4,12,0.8,180.0,M,18.0,M,1.0,0")[:-2]
    for s in (rmc, gga):
        old = fac_old(s, T0)
        new = fac_new(retime_nmea(s, SHIFT), T0 + SHIFT)
        assert new.sensor_ns - old.sensor_ns == SHIFT
    hdt = format_sentence("GPHDT,88.0,T")[:-2]
    assert retime_nmea(hdt, SHIFT) == hdt


def test_retimed_xbus_and_lidar_decode_to_the_shifted_time():
    utc = T0 + 123_456_789
    payload_items = [encode_packet_counter(7), encode_utc_time(utc)]
    old = mtdata2_frame(payload_items)
    new = retime_xbus(old, SHIFT)
    assert xbus_message(new, 0).sensor_ns == utc + SHIFT
    pkt = lidar(1000)
    stamp = int.from_bytes(retime_lidar(pkt, SHIFT)[1200:1204], "little")
    host = pkt.host_ns + SHIFT
    assert resolve_hour_ns(stamp, host) == resolve_hour_ns(1000 * 1327, pkt.host_ns) + SHIFT


# ------------------------------------------------------------------------------------- cli
def test_edge_run_without_a_rig_exits_2_naming_the_key(tmp_path):
    import subprocess

    config = tmp_path / "edge.toml"
    config.write_text('[daemon]\noutput_dir = "out"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli.main", "run", "--config", str(config)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    assert "daemon.rig" in proc.stderr and str(config) in proc.stderr


# -------------------------------------------------------------------------------- watchdog
def test_watchdog_pings_stop_while_the_pipeline_is_stuck(tmp_path, monkeypatch, caplog):
    """In-process daemon without sources: messages pushed into its queue; while the pipeline
    thread is held inside a push, the watchdog pings stop (systemd would restart the unit) and
    an ERROR names the stall; released, the pings resume and the shutdown is clean."""
    import time

    from edge.daemon.daemon import Daemon
    from edge.sim.rigdefaults import DEFAULT_RIG_TOML

    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_RIG_TOML)
    cfg = parse_config(
        f'[daemon]\nrig = "{rig}"\noutput_dir = "{tmp_path / "out"}"\n'
        "[daemon.lidar]\nenabled = false\n[daemon.recording]\nenabled = false\n"
        "[daemon.status]\nperiod_s = 0.5\nstall_s = 0.6\n",
        "edge.toml",
    )
    sock_path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(sock_path))
    server.settimeout(0.05)
    monkeypatch.setenv("NOTIFY_SOCKET", str(sock_path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # a ping every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    daemon = Daemon(cfg, source="edge.toml")
    release, inside = threading.Event(), threading.Event()
    thread = threading.Thread(target=lambda: daemon.run(install_signals=False), daemon=True)
    received: list[tuple[float, str]] = []

    def collect(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                received.append((time.monotonic(), server.recv(4096).decode()))

    try:
        with caplog.at_level(logging.INFO):
            thread.start()
            # the first ping comes once the daemon has started (seconds on a loaded box)
            started_by = time.monotonic() + 20.0
            while time.monotonic() < started_by and ("WATCHDOG=1" not in
                                                     (text for _, text in received)):
                collect(0.1)
            collect(0.3)
            pipeline = daemon.worker.pipeline

            def stuck(msg):
                inside.set()
                release.wait(30.0)

            monkeypatch.setattr(pipeline, "push", stuck)
            daemon.queue.push(XbusMessage(T0, T0, b"\xfa"))
            daemon.queue.push(XbusMessage(T0 + 1, T0 + 1, b"\xfa"))
            assert inside.wait(10.0)
            stalled_from = time.monotonic()
            collect(2.0)
            release.set()
            resumed_from = time.monotonic()
            collect(1.0)
            daemon.request_stop()
            thread.join(30.0)
    finally:
        release.set()
        server.close()
    assert not thread.is_alive()
    pings = [t for t, text in received if text == "WATCHDOG=1"]
    assert any(t < stalled_from for t in pings)
    late_in_stall = [t for t in pings if stalled_from + 1.0 < t < resumed_from]
    assert not late_in_stall
    assert any(t > resumed_from for t in pings)
    assert any("pipeline stalled" in r.getMessage() for r in caplog.records)
    assert any(text.startswith("READY=1") for _, text in received)


def test_quiet_streams_hand_the_open_chunk_to_the_os(tmp_path):
    """A copy of the open file taken after the streams went quiet (what a kill -9 leaves)
    already holds every message."""
    import shutil
    import time

    cfg = DaemonRecordingConfig(min_free_bytes=0)
    rec = RotatingRecorder(tmp_path / "rec", cfg, RecordingConfig(chunk_seconds=3600.0),
                           rig_toml=None, config_toml=None, queue_bound=1000)
    rec.start()
    try:
        msgs = _messages(50)
        for m in msgs:
            rec.push(m)
        deadline = time.monotonic() + 10.0
        copy = tmp_path / "killed.mcap"
        got: list = []
        while time.monotonic() < deadline and len(got) < len(msgs):
            time.sleep(0.2)
            shutil.copy(rec.current_file, copy)
            got = list(iter_raw(copy))
    finally:
        rec.stop()
    assert [m.host_ns for m in got] == [m.host_ns for m in msgs]


def _start_in_thread(tmp_path, daemon_keys: str):
    """A Daemon (default rig, no LiDAR, no recording, ``daemon_keys`` added to its [daemon]
    section) running in a thread, once its worker exists: (daemon, thread, [rc], output dir)."""
    import time

    from edge.daemon.daemon import Daemon
    from edge.sim.rigdefaults import DEFAULT_RIG_TOML

    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_RIG_TOML)
    out = tmp_path / "out"
    cfg = parse_config(
        f'[daemon]\nrig = "{rig}"\noutput_dir = "{out}"\n{daemon_keys}'
        "[daemon.lidar]\nenabled = false\n[daemon.recording]\nenabled = false\n",
        "edge.toml",
    )
    daemon = Daemon(cfg, source="edge.toml")
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(daemon.run(install_signals=False)))
    thread.start()
    deadline = time.monotonic() + 30.0
    while not hasattr(daemon, "worker") and time.monotonic() < deadline:
        time.sleep(0.01)
    return daemon, thread, rc, out


def test_shutdown_drain_is_bounded_and_the_outputs_are_written(tmp_path):
    """A backlog the pipeline cannot finish within ``shutdown_drain_s`` is counted, not waited
    for: the daemon still writes the map and the outputs and exits."""
    import time

    daemon, thread, rc, out = _start_in_thread(tmp_path, "shutdown_drain_s = 0.5\n")
    slow = daemon.worker.pipeline.push

    def push(msg):
        time.sleep(0.05)  # 20 messages/s: 200 queued take 10 s
        slow(msg)

    daemon.worker.pipeline.push = push
    for i in range(200):
        daemon.queue.push(XbusMessage(T0 + i, T0 + i, b"\xfa"))
    start = time.monotonic()
    daemon.request_stop()
    thread.join(30.0)
    assert not thread.is_alive() and rc == [0]
    assert time.monotonic() - start < 5.0
    status = json.loads((out / "daemon.json").read_text())
    left = status["pipeline"]["not_processed_at_shutdown"]
    assert 0 < left < 200
    assert left + status["pipeline"]["processed"].get("XbusMessage", 0) == 200
    assert (out / "inventory.csv").is_file() and (out / "report.json").is_file()


def test_oak_without_a_device_goes_on_lidar_only(tmp_path, caplog):
    pytest.importorskip("depthai")
    from edge.daemon.daemon import Daemon, Intake
    from edge.sim.rigdefaults import DEFAULT_RIG_TOML

    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_RIG_TOML)
    cfg = parse_config(
        f'[daemon]\nrig = "{rig}"\noutput_dir = "{tmp_path / "out"}"\n'
        '[daemon.lidar]\nenabled = false\n[daemon.camera]\nsource = "oak"\n',
        "edge.toml",
    )
    daemon = Daemon(cfg, source="edge.toml")
    with caplog.at_level(logging.WARNING):
        daemon._start_sources(Intake(daemon.queue, None))
    try:
        if daemon.sources:  # an OAK is attached to this machine: it is the camera source
            assert type(daemon.sources[0]).__name__ == "OakSource"
        else:
            assert any("continuing LiDAR-only" in r.getMessage() for r in caplog.records)
    finally:
        daemon._stop_sources()


def _pose_messages(seconds: float) -> list:
    """GNSS GGA fixes at 10 Hz and Xsens orientations at 100 Hz for ``seconds``, in time order,
    as the drivers make them (NMEA time of day, Xbus UtcTime)."""
    from drivers.xsens import encode_quaternion

    nmea = NmeaMessageFactory()
    out = []
    for k in range(int(seconds * 100)):
        t = T0 + k * 10_000_000
        items = [encode_packet_counter(k % 65536), encode_utc_time(t),
                 encode_quaternion((1.0, 0.0, 0.0, 0.0))]
        out.append(xbus_message(mtdata2_frame(items), t + 1_000_000))
        if k % 10 == 0:
            sod = (t // 10_000_000) % 8_640_000  # centiseconds of the UTC day
            hh, mm, ss, cs = sod // 360_000, sod // 6000 % 60, sod // 100 % 60, sod % 100
            north = 6150.0 + k * 1e-6
            body = (f"GPGGA,{hh:02d}{mm:02d}{ss:02d}.{cs:02d},{north:.6f},N,02417.0,E,4,12,0.8,"
                    "180.0,M,18.0,M,1.0,0000")
            out.append(nmea(format_sentence(body)[:-2], t + 30_000_000))
    return out


def test_the_signal_handler_takes_no_lock_the_interrupted_main_thread_may_hold(tmp_path):
    """A signal handler runs in the main thread between two of its bytecodes, possibly inside
    the main loop's own stop_event.wait() while that thread holds the Event's lock (a plain
    Lock): a handler that took it blocked forever (the daemon logged the signal and ran on, a
    restart under test_daemon_live.py never shut down). It records the signal, and the loop
    stops on it."""
    daemon, thread, rc, _ = _start_in_thread(tmp_path, "measure_workers = 0\n")
    handler = threading.Thread(target=daemon.request_stop, args=(signal.SIGTERM, None),
                               daemon=True)
    with daemon.stop_event._cond:  # what Event.wait holds before it waits
        handler.start()
        handler.join(2.0)
        assert not handler.is_alive()
    thread.join(30.0)
    assert not thread.is_alive() and rc == [0]


def test_live_pose_history_is_trimmed_so_memory_stays_flat(tmp_path):
    """The daemon's pipeline forgets pose samples older than ``pose_keep_s`` before the newest
    fix (a replay keeps them all): after 20 s of GNSS and IMU, about 5 s of each remain and the
    newest pose is still answered."""
    import time

    daemon, thread, rc, out = _start_in_thread(tmp_path, "pose_keep_s = 5.0\nmeasure_workers = 0\n")
    deadline = time.monotonic() + 30.0
    messages = _pose_messages(20.0)
    for m in messages:
        daemon.queue.push(m)
    while sum(daemon.worker.processed.values()) < len(messages) and time.monotonic() < deadline:
        time.sleep(0.05)
    def span_s() -> float:
        t = daemon.worker.pipeline.track.fixes()[0]
        return (int(t[-1]) - int(t[0])) / 1e9 if len(t) else 0.0

    while span_s() > 5.3 and time.monotonic() < deadline:  # the worker trims once a second
        time.sleep(0.05)
    daemon.request_stop()
    thread.join(30.0)
    assert not thread.is_alive() and rc == [0]
    track = daemon.worker.pipeline.track
    t_fix = track.fixes()[0]
    t_att = track.attitudes()[0]
    assert len(t_fix) > 0 and len(t_att) > 0
    newest = T0 + 19_990_000_000
    assert t_att[-1] == newest and t_fix[-1] == T0 + 19_900_000_000
    # 5 s kept (plus the samples that bracket the cut, and the second of IMU attitudes that
    # the heading average reads), not 20 s
    assert 4.9e9 <= t_fix[-1] - t_fix[0] <= 5.3e9
    assert 500 <= len(t_att) <= 650
    assert track.at(np.array([newest - 4_000_000_000, newest])).valid.all()
    status = json.loads((out / "daemon.json").read_text())
    assert status["pipeline"]["pose_samples_trimmed"] > 1500


def test_memory_counts_the_child_processes():
    """The status's memory includes the measurement worker's: a child process holding 64 MiB
    shows in ``children_rss_kib`` and in ``pss_kib``, where the interpreter's pages that both
    processes map count once (less than the two RSS summed)."""
    import subprocess

    from edge.daemon.procstats import child_pids, memory_kib

    code = "import sys; b = bytearray(64 << 20); print('ok', flush=True); sys.stdin.read()"
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"  # the 64 MiB are allocated by now
        assert child.pid in child_pids()
        mem = memory_kib()
        assert mem["children_rss_kib"] >= 64 << 10
        assert mem["rss_kib"] > 0 and mem["peak_rss_kib"] >= mem["rss_kib"]
        assert 64 << 10 <= mem["pss_kib"] < mem["rss_kib"] + mem["children_rss_kib"]
    finally:
        child.stdin.close()
        child.wait(10)
    assert child.pid not in child_pids()
