"""SerialSource over real pseudo-terminals: NMEA and Xbus at real rates, and unplug/replug.

The "device" is a pty pair; the port the source opens is a symlink the test owns (as udev
gives /dev/gnss0 -> /dev/ttyUSB0). Unplug closes the master and removes the link; replug makes
a new pty and points the link at it. Waits are bounded (a hung source fails the test instead
of hanging CI); how fast recovery is, is measured by ``bench()`` (run this file as a script).
"""

from __future__ import annotations

import datetime as dt
import itertools
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.messages import NmeaSentence, RawMessage, XbusMessage
from drivers.nmea import NmeaFramer, NmeaMessageFactory, format_sentence
from drivers.serial_source import SerialSource
from drivers.xsens import (
    XbusFramer,
    encode_acceleration,
    encode_packet_counter,
    encode_quaternion,
    encode_sample_time_fine,
    encode_utc_time,
    mtdata2_frame,
    xbus_message,
)

GUARD_S = 10.0  # upper bound on any wait: only there so a broken source cannot hang CI


class ListSink:
    """A RawSink that keeps what it gets (pushed from the source's thread)."""

    def __init__(self) -> None:
        self.messages: list[RawMessage] = []
        self._lock = threading.Lock()

    def push(self, msg: RawMessage) -> None:
        with self._lock:
            self.messages.append(msg)

    def __len__(self) -> int:
        with self._lock:
            return len(self.messages)


class PtyDevice:
    """A serial device as a pty pair behind a symlink at ``link``."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master = self.slave = -1
        self.replug()

    def replug(self) -> None:
        self.master, self.slave = os.openpty()
        tmp = self.link.with_suffix(".new")
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        self.link.unlink()
        os.close(self.master)
        os.close(self.slave)
        self.master = self.slave = -1

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]

    def close(self) -> None:
        if self.master >= 0:
            self.unplug()


@pytest.fixture
def device(tmp_path: Path):
    dev = PtyDevice(tmp_path / "ttyTEST")
    yield dev
    dev.close()


def wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + GUARD_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.005)


def _nmea_epoch(k: int) -> list[bytes]:
    """One 10 Hz epoch in u-blox order (RMC first, so it dates the epoch's GGA)."""
    t = f"1200{k // 10:02d}.{k % 10}0"
    return [
        format_sentence(f"GPRMC,{t},A,4404.1271,N,12118.8438,W,0.5,171.0,290322,,,R"),
        format_sentence(f"GPGGA,{t},4404.1271,N,12118.8438,W,4,14,0.8,1127.6,M,-20.3,M,1.0,0000"),
        format_sentence(f"GPGST,{t},0.01,0.02,0.01,10.0,0.015,0.012,0.03"),
        format_sentence(f"GNHDT,{244 + k / 10:.2f},T"),
    ]


def _xbus_frames(n: int, t0_ns: int) -> list[bytes]:
    # 0x0D, 0x11 (XON), 0x13 (XOFF) and 0x7F bytes in the payload check the port is raw.
    return [
        mtdata2_frame(
            [
                encode_packet_counter(k),
                encode_sample_time_fine(k * 100),
                encode_utc_time(t0_ns + k * 10_000_000),
                encode_quaternion((1.0, 0.0, 0.0, 0.0)),
                encode_acceleration((0.0, 0.0, 9.81)),
                (0x1070, bytes((0x0D, 0x11, 0x13, 0x7F))),
            ]
        )
        for k in range(n)
    ]


def test_nmea_at_10_hz_over_a_pty(device: PtyDevice) -> None:
    sink = ListSink()
    factory = NmeaMessageFactory()
    with SerialSource(str(device.link), 115200, NmeaFramer(), factory, sink) as source:
        assert source.wait_connected(GUARD_S)
        sent: list[bytes] = []
        for k in range(10):
            epoch = _nmea_epoch(k)
            device.write(b"".join(epoch[:2]))
            device.write(b"".join(epoch[2:]))
            sent += epoch
            time.sleep(0.1)
        wait_for(lambda: len(sink) == len(sent), "all sentences")
    got = sink.messages
    assert all(isinstance(m, NmeaSentence) for m in got)
    assert [m.sentence + b"\r\n" for m in got] == sent
    assert factory.counters == {}
    day = int(dt.datetime(2022, 3, 29, 12, tzinfo=dt.UTC).timestamp()) * 10**9
    gga = [m for m in got if m.sentence.startswith(b"$GPGGA")]
    assert [m.sensor_ns for m in gga] == [day + k * 100_000_000 for k in range(10)]
    hdt = [m for m in got if m.sentence.startswith(b"$GNHDT")]
    assert all(m.sensor_ns == m.host_ns for m in hdt)  # no time in HDT: host stamp
    assert all(b.host_ns >= a.host_ns for a, b in itertools.pairwise(got))
    assert source.counters["frames"] == len(sent)
    assert source.counters["bytes"] == sum(map(len, sent))


def test_xbus_at_100_hz_over_a_pty(device: PtyDevice) -> None:
    sink = ListSink()
    t0 = 1_700_000_000_000_000_000
    frames = _xbus_frames(50, t0)
    with SerialSource(str(device.link), 921600, XbusFramer(), xbus_message, sink) as source:
        assert source.wait_connected(GUARD_S)
        for k, frame in enumerate(frames):
            if k % 2:
                device.write(frame[:7])  # a frame split over two reads
                time.sleep(0.002)
                device.write(frame[7:])
            else:
                device.write(frame)
            time.sleep(0.01)
        wait_for(lambda: len(sink) == len(frames), "all frames")
    got = sink.messages
    assert all(isinstance(m, XbusMessage) for m in got)
    assert [m.frame for m in got] == frames
    assert [m.sensor_ns for m in got] == [t0 + k * 10_000_000 for k in range(50)]


def test_unplug_and_replug_recovers_with_one_line_each(
    device: PtyDevice, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="drivers.serial")
    sink = ListSink()
    frames = _xbus_frames(20, 1_700_000_000_000_000_000)
    source = SerialSource(str(device.link), 115200, XbusFramer(), xbus_message, sink)
    with source:
        assert source.wait_connected(GUARD_S)
        for frame in frames[:10]:
            device.write(frame)
            time.sleep(0.01)
        wait_for(lambda: len(sink) == 10, "frames before the unplug")
        device.unplug()
        wait_for(lambda: not source.connected, "the loss to be noticed")
        time.sleep(0.4)  # away long enough for several failed re-opens
        device.replug()
        assert source.wait_connected(GUARD_S)
        for frame in frames[10:]:
            device.write(frame)
            time.sleep(0.01)
        wait_for(lambda: len(sink) == 20, "frames after the replug")
    assert [m.frame for m in sink.messages] == frames
    lines = [r for r in caplog.records if r.name == "drivers.serial"]
    assert [(r.levelno, "lost" in r.getMessage()) for r in lines] == [
        (logging.WARNING, True),
        (logging.INFO, False),
    ]
    assert "recovered" in lines[1].getMessage()
    assert (source.counters["losses"], source.counters["reconnects"]) == (1, 1)


def test_device_absent_at_start_is_picked_up(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="drivers.serial")
    link = tmp_path / "ttyLATE"
    sink = ListSink()
    source = SerialSource(str(link), 115200, NmeaFramer(), NmeaMessageFactory(), sink)
    with source:
        time.sleep(0.3)
        assert not source.connected
        dev = PtyDevice(link)
        try:
            assert source.wait_connected(GUARD_S)
            dev.write(format_sentence("GNHDT,10.0,T"))
            wait_for(lambda: len(sink) == 1, "the first sentence")
        finally:
            source.stop()
            dev.close()
    messages = [r.getMessage() for r in caplog.records if r.name == "drivers.serial"]
    assert len(messages) == 2
    assert "unavailable" in messages[0] and "recovered" in messages[1]
    assert source.counters["reconnects"] == 0  # never connected before: not a re-connect


def test_a_failing_sink_does_not_stop_the_source(device: PtyDevice) -> None:
    class Flaky(ListSink):
        def push(self, msg: RawMessage) -> None:
            if len(self) == 0 and not getattr(self, "failed", False):
                self.failed = True
                raise RuntimeError("consumer bug")
            super().push(msg)

    sink = Flaky()
    with SerialSource(str(device.link), 115200, NmeaFramer(), NmeaMessageFactory(), sink) as src:
        assert src.wait_connected(GUARD_S)
        device.write(format_sentence("GNHDT,1.0,T") + format_sentence("GNHDT,2.0,T"))
        wait_for(lambda: len(sink) == 1, "the second sentence")
    assert [m.sentence for m in sink.messages] == [format_sentence("GNHDT,2.0,T").rstrip()]
    assert src.counters["sink_errors"] == 1


def bench() -> None:
    """Prints the time from replug to reconnection for several outage lengths (not a test)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        dev = PtyDevice(Path(tmp) / "ttyBENCH")
        source = SerialSource(str(dev.link), 115200, XbusFramer(), xbus_message, ListSink())
        with source:
            source.wait_connected(GUARD_S)
            for outage in (0.1, 0.5, 1.0, 2.0, 3.3, 4.0, 5.05, 6.0):
                dev.unplug()
                t_lost = time.monotonic()
                while source.connected:
                    time.sleep(0.001)
                detect = time.monotonic() - t_lost
                time.sleep(outage)
                dev.replug()
                t_back = time.monotonic()
                source.wait_connected(GUARD_S)
                print(
                    f"outage {outage:.1f} s: loss noticed in {detect * 1e3:.0f} ms, "
                    f"reconnected {time.monotonic() - t_back:.3f} s after replug"
                )
        dev.close()


if __name__ == "__main__":
    bench()
