"""Read UDP datagrams (Velodyne packets among them) from pcap and pcapng captures, with dpkt.

Supported: classic pcap (either byte order, micro- or nanosecond stamps) and pcapng; link types
Ethernet (with 802.1Q / QinQ VLAN tags), Linux cooked capture v1 (SLL) and v2 (SLL2), raw IPv4
and BSD loopback; IPv4 carrying UDP. Everything else is skipped and counted in ``PcapStats``:
non-IPv4 frames (ARP, IPv6, ...), non-UDP IPv4 (TCP, ICMP, ...), IP fragments (not reassembled:
a Velodyne packet of 1206 bytes never fragments on a 1500-byte MTU, so a fragment is foreign
traffic or a broken capture), frames cut short by the capture's snap length, and records dpkt
cannot parse. Capture stamps are converted to int64 UTC nanoseconds.
"""

from __future__ import annotations

import logging
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import BinaryIO

import dpkt
import dpkt.sll
import dpkt.sll2

from drivers.messages import VELODYNE_DATA_PORT, VELODYNE_POSITION_PORT, LidarPacket
from drivers.velodyne.calibration import PACKET_SIZE, POSITION_PACKET_SIZE, TIMESTAMP_OFFSET
from drivers.velodyne.encoder import HOUR_US, POSITION_TIMESTAMP_OFFSET, resolve_hour_ns

log = logging.getLogger(__name__)

DLT_NULL = 0
DLT_EN10MB = 1
DLT_RAW = 101
DLT_RAW_ALT = 12
DLT_LINUX_SLL = 113
DLT_LINUX_SLL2 = 276
_PCAP_MAGICS = {b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\xc3\xd4", b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d"}
_PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"
_ETH_P_IP = 0x0800


class PcapError(ValueError):
    """A file that cannot be read as a pcap/pcapng capture; the message names the file."""


@dataclass(frozen=True, slots=True)
class UdpDatagram:
    """One IPv4 UDP datagram: capture time ``ts_ns`` (int64 UTC ns), dotted-quad addresses,
    ports, and the UDP payload bytes."""

    ts_ns: int
    src: str
    dst: str
    sport: int
    dport: int
    payload: bytes


@dataclass(slots=True)
class PcapStats:
    """What a read saw: ``frames`` records read; ``udp`` datagrams yielded; skipped ``non_ipv4``,
    ``non_udp``, ``fragments``, ``truncated`` (cut by the snap length), ``malformed`` (unparseable
    records), ``unsupported_link`` (frames of a link type not listed above); and, for
    ``lidar_packets``, ``other_ports`` (UDP to other ports) and ``bad_length`` (a datagram on a
    Velodyne port of the wrong size). ``file_truncated`` is set where the file ends mid-record."""

    frames: int = 0
    udp: int = 0
    non_ipv4: int = 0
    non_udp: int = 0
    fragments: int = 0
    truncated: int = 0
    malformed: int = 0
    unsupported_link: int = 0
    other_ports: int = 0
    bad_length: int = 0
    lidar: int = 0
    file_truncated: bool = False

    @property
    def skipped(self) -> int:
        return (
            self.non_ipv4
            + self.non_udp
            + self.fragments
            + self.truncated
            + self.malformed
            + self.unsupported_link
        )

    def as_dict(self) -> dict[str, int | bool]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _open_reader(path: Path, f: BinaryIO) -> tuple[Iterator[tuple[float, bytes]], int, bool]:
    """A dpkt reader over ``f``; returns (records, link type, stamps are nanoseconds)."""
    magic = f.read(4)
    f.seek(0)
    try:
        if magic == _PCAPNG_MAGIC:
            reader = dpkt.pcapng.Reader(f)
            return iter(reader), reader.datalink(), False
        if magic in _PCAP_MAGICS:
            reader = dpkt.pcap.Reader(f)
            nano = magic in (b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")
            return iter(reader), reader.datalink(), nano
    except (dpkt.dpkt.Error, ValueError, struct.error, EOFError) as exc:
        raise PcapError(f"{path}: not a readable pcap/pcapng file ({exc})") from exc
    raise PcapError(
        f"{path}: not a pcap or pcapng file (starts with {magic.hex() or 'nothing'}); "
        "capture with tcpdump -w or Wireshark"
    )


def _ipv4(frame: bytes, link: int) -> dpkt.ip.IP | str | None:
    """The frame's IPv4 packet, or a string naming why there is none."""
    if link == DLT_EN10MB:
        eth = dpkt.ethernet.Ethernet(frame)
        ip = eth.data
    elif link == DLT_LINUX_SLL:
        ip = dpkt.sll.SLL(frame).data
    elif link == DLT_LINUX_SLL2:
        ip = dpkt.sll2.SLL2(frame).data
    elif link in (DLT_RAW, DLT_RAW_ALT):
        if not frame or frame[0] >> 4 != 4:
            return "non_ipv4"
        ip = dpkt.ip.IP(frame)
    elif link == DLT_NULL:
        if len(frame) < 4:
            return "malformed"
        family = struct.unpack("<I", frame[:4])[0]
        if family not in (socket.AF_INET, socket.htonl(socket.AF_INET)):
            return "non_ipv4"
        ip = dpkt.ip.IP(frame[4:])
    else:
        return "unsupported_link"
    if not isinstance(ip, dpkt.ip.IP):
        return "non_ipv4"
    return ip


def read_udp(path: str | Path, stats: PcapStats | None = None) -> Iterator[UdpDatagram]:
    """Yield the IPv4 UDP datagrams of a pcap/pcapng file in file order.

    Skipped frames are counted in ``stats`` (pass one to read the counts; it fills as the
    iterator advances). Raises ``PcapError`` naming the file for a missing, unreadable or
    non-capture file; a file cut off mid-record ends the iteration (``stats.file_truncated``).
    """
    path = Path(path)
    stats = stats if stats is not None else PcapStats()
    try:
        f = path.open("rb")
    except OSError as exc:
        raise PcapError(f"{path}: cannot open capture ({exc.strerror or exc})") from exc
    with f:
        records, link, nano = _open_reader(path, f)
        scale = 1 if nano else 1000
        while True:
            try:
                ts, frame = next(records)
            except StopIteration:
                return
            except (dpkt.dpkt.Error, ValueError, struct.error, EOFError) as exc:
                stats.file_truncated = True
                log.warning("%s: capture ends in a damaged record (%s)", path, exc)
                return
            stats.frames += 1
            datagram = _udp_of(frame, link, ts, scale, stats)
            if datagram is not None:
                stats.udp += 1
                yield datagram


def _stamp_ns(ts: object, scale: int) -> int:
    """dpkt's stamp (float seconds, or a Decimal-like for nanosecond files) to int ns."""
    if isinstance(ts, float):
        whole = int(ts)
        return whole * 1_000_000_000 + round((ts - whole) * 1e6) * scale
    return int(ts * 1_000_000_000)  # type: ignore[operator]


def _udp_of(
    frame: bytes, link: int, ts: object, scale: int, stats: PcapStats
) -> UdpDatagram | None:
    try:
        ip = _ipv4(frame, link)
    except (dpkt.dpkt.NeedData, dpkt.dpkt.UnpackError, struct.error, ValueError):
        stats.truncated += 1
        return None
    if isinstance(ip, str):
        setattr(stats, ip, getattr(stats, ip) + 1)
        return None
    if ip.v != 4:
        stats.non_ipv4 += 1
        return None
    if ip.mf or ip.offset:
        stats.fragments += 1
        return None
    if ip.p != dpkt.ip.IP_PROTO_UDP:
        stats.non_udp += 1
        return None
    udp = ip.data
    if not isinstance(udp, dpkt.udp.UDP):
        stats.truncated += 1
        return None
    payload = bytes(udp.data)
    if udp.ulen < 8 or len(payload) != udp.ulen - 8:
        stats.truncated += 1
        return None
    return UdpDatagram(
        ts_ns=_stamp_ns(ts, scale),
        src=socket.inet_ntoa(ip.src),
        dst=socket.inet_ntoa(ip.dst),
        sport=udp.sport,
        dport=udp.dport,
        payload=payload,
    )


def lidar_packets(
    path: str | Path,
    *,
    data_port: int = VELODYNE_DATA_PORT,
    position_port: int = VELODYNE_POSITION_PORT,
    stats: PcapStats | None = None,
) -> Iterator[LidarPacket]:
    """Yield the Velodyne data and position packets of a capture as ``LidarPacket`` with
    ``host_ns`` the capture time and ``sensor_ns`` the packet's own stamp (microseconds past the
    hour) resolved against it. Datagrams to other ports and wrong-sized ones are counted in
    ``stats`` (``other_ports``, ``bad_length``) and skipped."""
    stats = stats if stats is not None else PcapStats()
    for datagram in read_udp(path, stats):
        port = datagram.dport
        payload = datagram.payload
        if port == data_port:
            size, offset = PACKET_SIZE, TIMESTAMP_OFFSET
        elif port == position_port:
            size, offset = POSITION_PACKET_SIZE, POSITION_TIMESTAMP_OFFSET
        else:
            stats.other_ports += 1
            continue
        if len(payload) != size:
            stats.bad_length += 1
            continue
        stamp_us = int.from_bytes(payload[offset : offset + 4], "little")
        host_ns = datagram.ts_ns
        sensor_ns = resolve_hour_ns(stamp_us, host_ns) if stamp_us < HOUR_US else host_ns
        stats.lidar += 1
        yield LidarPacket(host_ns=host_ns, sensor_ns=sensor_ns, data=payload, port=port)
