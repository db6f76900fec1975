"""Live Velodyne source: UDP data (2368) and position (8308) packets from the sensor.

One receive thread polls both sockets and pushes every packet to a ``RawSink`` as a
``LidarPacket`` stamped with the host receive time (the kernel's arrival stamp, Linux
``SO_TIMESTAMPNS``; elsewhere ``time.time_ns()`` when it is read) and the sensor time resolved
from the packet's microseconds-past-the-hour stamp: a packet that waits in the socket buffer
while the thread is busy or has no turn keeps the time it arrived. Kernel drops are read exactly
from the Linux ``SO_RXQ_OVFL`` ancillary data (the socket's cumulative drop count, delivered with
each datagram) and, for drops after the last datagram, from ``/proc/net/udp``; where neither is
available ``kernel_drops_exact`` is False. The socket only ever receives; nothing is sent.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, fields

from drivers.messages import VELODYNE_DATA_PORT, VELODYNE_POSITION_PORT, LidarPacket, RawSink
from drivers.velodyne.calibration import (
    BLOCKS_PER_PACKET,
    PACKET_SIZE,
    POSITION_PACKET_SIZE,
    RETURN_DUAL,
    RETURN_MODE_OFFSET,
    TIMESTAMP_OFFSET,
    table_for,
)
from drivers.velodyne.encoder import HOUR_US, POSITION_TIMESTAMP_OFFSET, resolve_hour_ns
from drivers.velodyne.errors import VelodyneError

log = logging.getLogger(__name__)

SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
#: the kernel's receive stamp of each datagram (struct timespec, CLOCK_REALTIME) as ancillary data
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = {16: struct.Struct("=qq"), 8: struct.Struct("=ii")}  # 64-bit, 32-bit time_t
_MAX_DATAGRAM = 65535
_GAP_FACTOR = 1.5
"""A stamp step above 1.5 packet periods is a gap (a lost packet or a sensor pause)."""


class UdpSourceError(VelodyneError, OSError):
    """A socket that cannot be opened or bound (port in use, bad address)."""


@dataclass(slots=True)
class UdpCounters:
    """Receive statistics. ``kernel_drops_*``: datagrams the kernel dropped because the socket's
    receive buffer was full; ``gaps``: steps in the data-packet stamp beyond 1.5 packet periods,
    ``missing_packets`` the packets they stand for; ``bad_packets``: datagrams of the wrong size
    for their port (not pushed); ``sink_errors``: exceptions raised by the sink (logged)."""

    received_data: int = 0
    received_position: int = 0
    kernel_drops_data: int = 0
    kernel_drops_position: int = 0
    bad_packets: int = 0
    gaps: int = 0
    missing_packets: int = 0
    sink_errors: int = 0

    @property
    def kernel_drops(self) -> int:
        return self.kernel_drops_data + self.kernel_drops_position

    def as_dict(self) -> dict[str, int]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["kernel_drops"] = self.kernel_drops
        return out


def _proc_drops(sock: socket.socket) -> int | None:
    """The socket's drop count from /proc/net/udp (matched by inode), or None."""
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == inode:
                        return int(cols[-1])
    except (OSError, ValueError, StopIteration):
        return None
    return None


class VelodyneUdpSource:
    """Receive a Velodyne's UDP packets and push them to ``sink``.

    ``host`` is the local address to bind (``"0.0.0.0"`` for all interfaces); a port of 0 binds
    an ephemeral port (see ``ports`` after ``start``). ``rcvbuf_bytes`` sizes each socket's
    receive buffer for bursts (SO_RCVBUFFORCE where permitted, else SO_RCVBUF, capped by
    net.core.rmem_max; the size obtained is in ``rcvbuf_actual``). ``model`` sets the packet
    period used for gap counting. ``kernel_stamps``: whether the kernel stamps each datagram's
    arrival (else it is stamped when read). Use ``start()``/``stop()`` or a ``with`` block.
    """

    def __init__(
        self,
        sink: RawSink,
        *,
        host: str = "0.0.0.0",
        data_port: int = VELODYNE_DATA_PORT,
        position_port: int = VELODYNE_POSITION_PORT,
        rcvbuf_bytes: int = 4 << 20,
        model: str = "VLP-16",
    ) -> None:
        self.sink = sink
        self.host = host
        self.data_port = data_port
        self.position_port = position_port
        self.rcvbuf_bytes = int(rcvbuf_bytes)
        table = table_for(model)
        self._period_us = BLOCKS_PER_PACKET * table.block_us
        self.counters = UdpCounters()
        self.kernel_drops_exact = SO_RXQ_OVFL is not None
        self.kernel_stamps = SO_TIMESTAMPNS is not None
        self.rcvbuf_actual: dict[int, int] = {}
        self._sockets: dict[int, socket.socket] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._last_stamp_us: int | None = None

    @property
    def ports(self) -> tuple[int, int]:
        """(data_port, position_port) actually bound (after ``start``)."""
        return self.data_port, self.position_port

    def _open(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if SO_RCVBUFFORCE is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, self.rcvbuf_bytes)
                except OSError:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
            else:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
            if SO_RXQ_OVFL is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                except OSError:
                    self.kernel_drops_exact = False
            if SO_TIMESTAMPNS is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                except OSError:
                    self.kernel_stamps = False
            sock.bind((self.host, port))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise UdpSourceError(f"cannot open UDP {self.host}:{port}: {exc}") from exc
        return sock

    def start(self) -> None:
        """Bind both sockets and start the receive thread."""
        if self._thread is not None:
            return
        data = self._open(self.data_port)
        try:
            position = self._open(self.position_port)
        except UdpSourceError:
            data.close()
            raise
        self.data_port = data.getsockname()[1]
        self.position_port = position.getsockname()[1]
        self._sockets = {self.data_port: data, self.position_port: position}
        for port, sock in self._sockets.items():
            self.rcvbuf_actual[port] = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="velodyne-udp", daemon=True)
        self._thread.start()
        log.info("Velodyne UDP source on %s ports %d/%d", self.host, *self.ports)

    def stop(self) -> None:
        """Stop the thread after it has drained what is queued, update the drop counters from
        /proc, and close the sockets."""
        if self._thread is None:
            return
        self._stop.set()
        if self._wake_w is not None:
            os.write(self._wake_w, b"x")
        self._thread.join()
        self._thread = None
        self._refresh_proc_drops()
        for sock in self._sockets.values():
            sock.close()
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None

    def refresh_drops(self) -> None:
        """Bring the kernel drop counters up to date while running (reads /proc/net/udp)."""
        self._refresh_proc_drops()

    def _refresh_proc_drops(self) -> None:
        for port, sock in self._sockets.items():
            if sock.fileno() < 0:
                continue
            drops = _proc_drops(sock)
            if drops is None:
                continue
            if port == self.data_port:
                self.counters.kernel_drops_data = max(self.counters.kernel_drops_data, drops)
            else:
                self.counters.kernel_drops_position = max(
                    self.counters.kernel_drops_position, drops
                )

    def __enter__(self) -> VelodyneUdpSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        poller = select.poll()
        by_fd = {sock.fileno(): (port, sock) for port, sock in self._sockets.items()}
        for fd in by_fd:
            poller.register(fd, select.POLLIN)
        assert self._wake_r is not None
        poller.register(self._wake_r, select.POLLIN)
        ancsize = (socket.CMSG_SPACE(4) if SO_RXQ_OVFL is not None else 0) + (
            socket.CMSG_SPACE(16) if SO_TIMESTAMPNS is not None else 0)
        while True:
            events = poller.poll(500)
            for fd, _ in events:
                if fd in by_fd:
                    port, sock = by_fd[fd]
                    self._drain(port, sock, ancsize)
            if self._stop.is_set():
                for port, sock in by_fd.values():  # what arrived before stop() was called
                    self._drain(port, sock, ancsize)
                return

    def _drain(self, port: int, sock: socket.socket, ancsize: int) -> None:
        is_data = port == self.data_port
        # LidarPacket.port is the role's standard number whatever port was bound: downstream
        # (the pipeline, the recording layout) tells data from position packets by it
        role_port = VELODYNE_DATA_PORT if is_data else VELODYNE_POSITION_PORT
        push = self.sink.push
        counters = self.counters
        while True:
            try:
                data, ancdata, _flags, _addr = sock.recvmsg(_MAX_DATAGRAM, ancsize)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.warning("Velodyne UDP receive error on port %d: %s", port, exc)
                return
            host_ns = None
            for level, kind, value in ancdata:
                if level != socket.SOL_SOCKET:
                    continue
                if kind == SO_TIMESTAMPNS and len(value) in _TIMESPEC:
                    sec, nsec = _TIMESPEC[len(value)].unpack(value)
                    host_ns = sec * 1_000_000_000 + nsec
                elif kind == SO_RXQ_OVFL and len(value) >= 4:
                    drops = struct.unpack("=I", value[:4])[0]
                    if is_data:
                        counters.kernel_drops_data = max(counters.kernel_drops_data, drops)
                    else:
                        counters.kernel_drops_position = max(counters.kernel_drops_position, drops)
            if host_ns is None:
                host_ns = time.time_ns()
            if is_data:
                if len(data) != PACKET_SIZE:
                    counters.bad_packets += 1
                    continue
                counters.received_data += 1
                stamp_us = int.from_bytes(data[TIMESTAMP_OFFSET : TIMESTAMP_OFFSET + 4], "little")
                self._track_gap(stamp_us, data[RETURN_MODE_OFFSET] == RETURN_DUAL)
            else:
                if len(data) != POSITION_PACKET_SIZE:
                    counters.bad_packets += 1
                    continue
                counters.received_position += 1
                offset = POSITION_TIMESTAMP_OFFSET
                stamp_us = int.from_bytes(data[offset : offset + 4], "little")
            sensor_ns = resolve_hour_ns(stamp_us, host_ns) if stamp_us < HOUR_US else host_ns
            try:
                push(LidarPacket(host_ns=host_ns, sensor_ns=sensor_ns, data=data, port=role_port))
            except Exception:
                counters.sink_errors += 1
                log.exception("sink failed on a Velodyne packet")

    def _track_gap(self, stamp_us: int, dual: bool) -> None:
        last = self._last_stamp_us
        self._last_stamp_us = stamp_us
        if last is None:
            return
        period = self._period_us / 2 if dual else self._period_us
        step = (stamp_us - last) % HOUR_US
        if period * _GAP_FACTOR < step < HOUR_US // 2:
            self.counters.gaps += 1
            self.counters.missing_packets += max(1, round(step / period) - 1)
