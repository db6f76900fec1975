"""The simulated rig: a recording played onto real wires at its real rate, re-timed to now.

- LiDAR: every data and position packet sent as a UDP datagram to 127.0.0.1 (the daemon's
  ports) at its recorded receive time plus ``shift_ns``;
- GNSS: every NMEA sentence (with CR LF) written into the master side of a real pty pair whose
  slave the daemon opens as its serial port; IMU: every Xbus frame into another pty;
- camera frames are not sent here: the daemon plays them itself (``camera = "recording"``) with
  ``recording_delay_s = shift_ns / 1e9``, through the same interface as the OAK.

Re-timing: a live box sees sensor stamps that agree with its own clock (the Velodyne resolves
its microseconds-past-the-hour against it, NMEA gets its date from RMC). So every payload is
rewritten by ``shift_ns`` (a whole number of seconds): the Velodyne's timestamp field, NMEA
time and date fields (checksum recomputed), the Xbus UtcTime item (checksum recomputed). The
positions, ranges and everything else are the recording's bytes.

Use as a library (the live test) or a script::

    python tests/live_rig.py REC.mcap --data-port 2368 --position-port 8308 [--seconds S]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import socket
import struct
import sys
import threading
import time
import tty
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from drivers.messages import VELODYNE_DATA_PORT, LidarPacket, NmeaSentence, RawMessage, XbusMessage
from drivers.nmea import format_sentence
from drivers.velodyne.calibration import TIMESTAMP_OFFSET
from drivers.velodyne.encoder import HOUR_US, POSITION_TIMESTAMP_OFFSET
from drivers.xsens import parse_frame, xbus_frame
from drivers.xsens.xdi import MID_MTDATA2, Xdi

NS_PER_S = 1_000_000_000
_UTC = struct.Struct(">IHBBBBBB")


# ------------------------------------------------------------------------------ re-timing
def retime_lidar(packet: LidarPacket, shift_ns: int) -> bytes:
    """The packet's bytes with its microseconds-past-the-hour stamp moved by ``shift_ns``."""
    data = bytearray(packet.data)
    offset = TIMESTAMP_OFFSET if packet.port == VELODYNE_DATA_PORT else POSITION_TIMESTAMP_OFFSET
    old = int.from_bytes(data[offset : offset + 4], "little")
    if old >= HOUR_US:  # not a valid stamp: leave it as the sensor sent it
        return bytes(data)
    new = (old + shift_ns // 1000) % HOUR_US
    data[offset : offset + 4] = new.to_bytes(4, "little")
    return bytes(data)


def _shift_tod(text: str, shift_ns: int) -> tuple[str, int]:
    """An NMEA ``hhmmss[.ss]`` moved by ``shift_ns`` (whole seconds); returns it and the days
    it crossed."""
    hh, mm, ss = int(text[0:2]), int(text[2:4]), int(text[4:6])
    seconds = hh * 3600 + mm * 60 + ss + shift_ns // NS_PER_S
    days, rest = divmod(seconds, 86400)
    hh, rest = divmod(rest, 3600)
    mm, ss = divmod(rest, 60)
    return f"{hh:02d}{mm:02d}{ss:02d}{text[6:]}", days


def retime_nmea(sentence: bytes, shift_ns: int) -> bytes:
    """A sentence with its UTC time (GGA, RMC, GST, ZDA, GLL) and date (RMC, ZDA) moved by
    ``shift_ns`` (whole seconds), checksum recomputed; other sentences unchanged."""
    line = sentence.rstrip(b"\r\n")
    if b"*" not in line or len(line) < 7:
        return line
    body = line[1 : line.rindex(b"*")].decode("ascii", "replace")
    fields = body.split(",")
    kind = fields[0][2:]
    time_field = {"GGA": 1, "RMC": 1, "GST": 1, "ZDA": 1, "GLL": 5}.get(kind)
    if time_field is None or len(fields) <= time_field or len(fields[time_field]) < 6:
        return line
    fields[time_field], days = _shift_tod(fields[time_field], shift_ns)
    if kind == "RMC" and len(fields) > 9 and len(fields[9]) == 6:
        d = dt.datetime.strptime(fields[9], "%d%m%y").date() + dt.timedelta(days=days)
        fields[9] = d.strftime("%d%m%y")
    elif kind == "ZDA" and len(fields) > 4 and fields[2] and fields[3] and fields[4]:
        d = dt.date(int(fields[4]), int(fields[3]), int(fields[2])) + dt.timedelta(days=days)
        fields[2], fields[3], fields[4] = f"{d.day:02d}", f"{d.month:02d}", f"{d.year:04d}"
    return format_sentence(",".join(fields)).rstrip(b"\r\n")


def retime_xbus(frame: bytes, shift_ns: int) -> bytes:
    """An MTData2 frame with its UtcTime item moved by ``shift_ns``, checksum recomputed."""
    try:
        parsed = parse_frame(frame)
    except Exception:
        return frame
    if parsed.mid != MID_MTDATA2:
        return frame
    payload = bytearray(parsed.payload)
    i = 0
    while i + 3 <= len(payload):
        xdi = int.from_bytes(payload[i : i + 2], "big")
        size = payload[i + 2]
        start = i + 3
        if xdi == Xdi.UTC_TIME and size == _UTC.size and start + size <= len(payload):
            ns, year, month, day, hour, minute, second, flags = _UTC.unpack_from(payload, start)
            t = dt.datetime(year, month, day, hour, minute, second, tzinfo=dt.UTC)
            t += dt.timedelta(seconds=shift_ns // NS_PER_S)
            _UTC.pack_into(payload, start, ns, t.year, t.month, t.day, t.hour, t.minute,
                           t.second, flags)
        i = start + size
    return xbus_frame(parsed.mid, bytes(payload), bid=parsed.bid)


# ------------------------------------------------------------------------------ the wires
class PtyPort:
    """A serial "device": a pty pair in raw mode; the daemon opens ``path`` (the slave)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        self.path = os.ttyname(self.slave)
        self.written = 0

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]
        self.written += len(data)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@dataclass
class RigTargets:
    host: str
    data_port: int
    position_port: int
    gnss: PtyPort | None
    imu: PtyPort | None


class LiveRig:
    """A RawSink that puts each message on its wire (UDP datagram, pty bytes) re-timed by
    ``shift_ns``. ``sent`` counts by kind; camera frames are counted as ``camera_skipped``."""

    def __init__(self, targets: RigTargets, shift_ns: int) -> None:
        if shift_ns % NS_PER_S:
            raise ValueError("shift_ns must be a whole number of seconds")
        self.t = targets
        self.shift_ns = shift_ns
        self.sent: Counter[str] = Counter()
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def push(self, msg: RawMessage) -> None:
        shift = self.shift_ns
        if isinstance(msg, LidarPacket):
            port = self.t.data_port if msg.port == VELODYNE_DATA_PORT else self.t.position_port
            self._udp.sendto(retime_lidar(msg, shift), (self.t.host, port))
            self.sent["lidar"] += 1
        elif isinstance(msg, NmeaSentence):
            if self.t.gnss is not None:
                self.t.gnss.write(retime_nmea(msg.sentence, shift) + b"\r\n")
                self.sent["nmea"] += 1
        elif isinstance(msg, XbusMessage):
            if self.t.imu is not None:
                self.t.imu.write(retime_xbus(msg.frame, shift))
                self.sent["xbus"] += 1
        else:
            self.sent["camera_skipped"] += 1

    def close(self) -> None:
        self._udp.close()


def load_messages(recording: str | Path, seconds: float | None = None) -> list[RawMessage]:
    """The LiDAR, NMEA and Xbus messages of a recording in log-time order (the camera frames are
    the daemon's to play), optionally only the first ``seconds``."""
    from edge.config import ReplayConfig
    from edge.recording import layout
    from edge.recording.replay import iter_raw

    topics = {
        layout.TOPIC_VELODYNE_PACKETS: "lidar",
        layout.TOPIC_VELODYNE_UDP: "lidar",
        layout.TOPIC_NMEA: "nmea",
        layout.TOPIC_XBUS: "xbus",
    }
    out: list[RawMessage] = []
    first: int | None = None
    for msg in iter_raw(recording, config=ReplayConfig(topics=topics)):
        first = msg.host_ns if first is None else first
        if seconds is not None and msg.host_ns - first > seconds * NS_PER_S:
            break
        out.append(msg)
    return out


def play(
    messages: list[RawMessage],
    rig: LiveRig,
    stop: threading.Event | None = None,
) -> dict[str, float]:
    """Send ``messages`` at their recorded host times plus the rig's shift (busy-free: sleeps
    until the next one is due, then sends every message that is due). Returns how far behind
    schedule sends ran (``late_p99_ms``, ``late_max_ms``)."""
    stop = stop or threading.Event()
    lates: list[int] = []
    shift = rig.shift_ns
    i, n = 0, len(messages)
    while i < n and not stop.is_set():
        now = time.time_ns()
        due = messages[i].host_ns + shift
        if due > now:
            time.sleep(min((due - now) / 1e9, 0.2))
            continue
        while i < n and messages[i].host_ns + shift <= now:
            lates.append(now - (messages[i].host_ns + shift))
            rig.push(messages[i])
            i += 1
    lates.sort()
    if not lates:
        return {"late_p99_ms": 0.0, "late_max_ms": 0.0}
    return {
        "late_p99_ms": lates[int(0.99 * (len(lates) - 1))] / 1e6,
        "late_max_ms": lates[-1] / 1e6,
    }


def play_looped(
    messages: list[RawMessage], rig: LiveRig, loops: int, stop: threading.Event | None = None
) -> list[dict[str, float]]:
    """``play`` the messages ``loops`` times back to back, each pass re-timed one recording
    length (whole seconds, plus one) later than the last: a long drive from a short recording
    (the vehicle jumps back to the start each pass; time runs on)."""
    period = -(-(messages[-1].host_ns - messages[0].host_ns) // NS_PER_S) * NS_PER_S + NS_PER_S
    out = []
    for _ in range(loops):
        out.append(play(messages, rig, stop))
        rig.shift_ns += period
    return out


def shift_to_start_at(messages: list[RawMessage], start_ns: int) -> int:
    """The whole-second shift that puts the first message at or just after ``start_ns``."""
    delta = start_ns - messages[0].host_ns
    return -(-delta // NS_PER_S) * NS_PER_S


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--data-port", type=int, default=2368)
    p.add_argument("--position-port", type=int, default=8308)
    p.add_argument("--seconds", type=float)
    args = p.parse_args(argv)
    messages = load_messages(args.recording, args.seconds)
    gnss, imu = PtyPort(), PtyPort()
    print(f"GNSS pty: {gnss.path}\nIMU pty: {imu.path}", flush=True)
    shift = shift_to_start_at(messages, time.time_ns() + 3 * NS_PER_S)
    print(f"shift: {shift / 1e9:.0f} s (camera recording_delay_s = {shift // NS_PER_S})",
          flush=True)
    rig = LiveRig(RigTargets(args.host, args.data_port, args.position_port, gnss, imu), shift)
    try:
        print(play(messages, rig), dict(rig.sent))
    finally:
        rig.close()
        gnss.close()
        imu.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
