"""The live UDP source over real sockets on 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from drivers.messages import VELODYNE_DATA_PORT, LidarPacket
from drivers.velodyne import VelodyneUdpSource, encode_position_packet
from drivers.velodyne.encoder import HOUR_US
from drivers.velodyne.synthetic import synthetic_packets
from drivers.velodyne.udp import SO_TIMESTAMPNS

LOCALHOST = "127.0.0.1"
REAL_RATE_PPS = 754


class ListSink:
    """Collects what the source pushes; optionally slow, to force the kernel to drop."""

    def __init__(self, stall_every: int = 0, stall_s: float = 0.0) -> None:
        self.packets: list[LidarPacket] = []
        self.stall_every = stall_every
        self.stall_s = stall_s

    def push(self, msg: LidarPacket) -> None:  # type: ignore[override]
        self.packets.append(msg)
        if self.stall_every and len(self.packets) % self.stall_every == 0:
            time.sleep(self.stall_s)


def _stamped(data: bytes, stamp_us: int) -> bytes:
    return data[:1200] + stamp_us.to_bytes(4, "little") + data[1204:]


def _wait_until_quiet(count, quiet_s: float = 0.5, limit_s: float = 30.0) -> None:
    """Wait until ``count()`` stops changing for ``quiet_s`` (the receiver has drained)."""
    deadline = time.monotonic() + limit_s
    last, since = count(), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = count()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return


def test_real_rate_for_ten_seconds_drops_nothing() -> None:
    raw, _ = synthetic_packets(REAL_RATE_PPS, seed=11)
    sink = ListSink()
    with VelodyneUdpSource(sink, host=LOCALHOST, data_port=0, position_port=0) as source:
        data_port, position_port = source.ports
        sent: list[bytes] = []
        sent_position = 0
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        start = time.monotonic()
        stamp0_us = (time.time_ns() // 1000) % HOUR_US
        for i in range(10 * REAL_RATE_PPS):
            target = start + i / REAL_RATE_PPS
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp_us = (stamp0_us + round(i * 1327.104)) % HOUR_US
            packet = _stamped(raw[i % len(raw)].tobytes(), stamp_us)
            sender.sendto(packet, (LOCALHOST, data_port))
            sent.append(packet)
            if i % REAL_RATE_PPS == 0:
                nmea = b"$GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010126,,*00"
                sender.sendto(encode_position_packet(stamp_us, nmea), (LOCALHOST, position_port))
                sent_position += 1
        sender.close()
        _wait_until_quiet(lambda: len(sink.packets))
    counters = source.counters
    assert source.kernel_drops_exact
    assert counters.kernel_drops == 0
    assert counters.received_data == len(sent) == 7540
    assert counters.received_position == sent_position == 10
    assert counters.gaps == 0 and counters.bad_packets == 0
    data_packets = [p for p in sink.packets if p.port == VELODYNE_DATA_PORT]
    assert [p.data for p in data_packets] == sent
    for p in sink.packets:
        assert abs(p.sensor_ns - p.host_ns) < 2_000_000_000  # hour resolved against host time


def test_flat_out_drop_counter_is_exact() -> None:
    raw, _ = synthetic_packets(100, seed=12)
    payloads = [raw[i].tobytes() for i in range(100)]
    sink = ListSink(stall_every=200, stall_s=0.01)
    n_sent = 20000
    with VelodyneUdpSource(
        sink, host=LOCALHOST, data_port=0, position_port=0, rcvbuf_bytes=32 * 1024
    ) as source:
        data_port = source.ports[0]

        def flood() -> None:
            sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for i in range(n_sent):
                sender.sendto(payloads[i % 100], (LOCALHOST, data_port))
            sender.close()

        thread = threading.Thread(target=flood)
        thread.start()
        thread.join()
        _wait_until_quiet(lambda: len(sink.packets))
    counters = source.counters
    received = counters.received_data
    assert received == len(sink.packets)
    assert counters.kernel_drops_data > 0  # the small buffer and the stalling sink force drops
    assert counters.kernel_drops_data == n_sent - received


def test_gaps_and_bad_datagrams_are_counted() -> None:
    raw, _ = synthetic_packets(10, seed=13)
    sink = ListSink()
    with VelodyneUdpSource(sink, host=LOCALHOST, data_port=0, position_port=0) as source:
        data_port, position_port = source.ports
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in (0, 1, 2, 6, 7):  # 3 packets missing between 2 and 6
            sender.sendto(raw[i].tobytes(), (LOCALHOST, data_port))
        sender.sendto(b"\x00" * 100, (LOCALHOST, data_port))
        sender.sendto(b"\x00" * 1206, (LOCALHOST, position_port))
        sender.close()
        _wait_until_quiet(lambda: source.counters.received_data + source.counters.bad_packets)
    assert source.counters.received_data == 5
    assert source.counters.bad_packets == 2
    assert source.counters.gaps == 1 and source.counters.missing_packets == 3
    assert len(sink.packets) == 5


class ArrivalSink(ListSink):
    """Also notes when each packet reached it (time.time_ns()); the first push stalls the
    receive thread for ``stall_s``, and ``stalling`` is set as it starts to."""

    def __init__(self, stall_s: float) -> None:
        super().__init__()
        self.first_stall_s = stall_s
        self.pushed_ns: list[int] = []
        self.stalling = threading.Event()

    def push(self, msg: LidarPacket) -> None:  # type: ignore[override]
        self.pushed_ns.append(time.time_ns())
        super().push(msg)
        if len(self.packets) == 1:
            self.stalling.set()
            time.sleep(self.first_stall_s)


@pytest.mark.skipif(SO_TIMESTAMPNS is None,
                    reason="no SO_TIMESTAMPNS on this platform: stamps are taken when read")
def test_a_packet_read_late_keeps_its_arrival_stamp() -> None:
    """With the kernel's receive stamps, a packet that waits in the socket buffer while the
    thread is busy (here: in a sink that stalls) is stamped when it arrived, not when read."""
    raw, _ = synthetic_packets(2, seed=17)
    sink = ArrivalSink(stall_s=0.5)
    with VelodyneUdpSource(sink, host=LOCALHOST, data_port=0, position_port=0) as source:
        assert source.kernel_stamps  # where the platform has the option, the socket takes it
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.sendto(raw[0].tobytes(), (LOCALHOST, source.ports[0]))
        assert sink.stalling.wait(10), "the first packet never reached the sink"
        before_ns = time.time_ns()
        sender.sendto(raw[1].tobytes(), (LOCALHOST, source.ports[0]))
        after_ns = time.time_ns()
        sender.close()
        _wait_until_quiet(lambda: len(sink.packets))
    assert len(sink.packets) == 2
    stamp_ns, pushed_ns = sink.packets[1].host_ns, sink.pushed_ns[1]
    assert before_ns <= stamp_ns <= after_ns + 50_000_000  # loopback delivers within the send
    assert pushed_ns - stamp_ns > 100_000_000  # it waited out (part of) the 0.5 s stall


def test_port_in_use_is_a_typed_error() -> None:
    from drivers.velodyne import UdpSourceError

    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind((LOCALHOST, 0))
    try:
        source = VelodyneUdpSource(
            ListSink(), host=LOCALHOST, data_port=blocker.getsockname()[1], position_port=0
        )
        with pytest.raises(UdpSourceError, match="cannot open"):
            source.start()
    finally:
        blocker.close()
