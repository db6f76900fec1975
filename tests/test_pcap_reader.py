"""pcap / pcapng reading: files written with dpkt in the test, every link type, skipped traffic."""

from __future__ import annotations

import socket
import struct
from pathlib import Path

import dpkt
import pytest

from drivers.pcap import PcapError, PcapStats, lidar_packets, read_udp
from drivers.velodyne import encode_position_packet
from drivers.velodyne.synthetic import synthetic_packets

T0 = 1_781_002_800  # a top of the hour, UTC seconds
SENSOR = "192.168.1.201"
HOST = "192.168.1.77"


def _ip(payload: bytes, sport: int, dport: int, *, proto: str = "udp", mf: int = 0) -> dpkt.ip.IP:
    if proto == "udp":
        data = dpkt.udp.UDP(sport=sport, dport=dport, data=payload)
        data.ulen = 8 + len(payload)
        p = dpkt.ip.IP_PROTO_UDP
    else:
        data = dpkt.tcp.TCP(sport=sport, dport=dport, data=payload)
        p = dpkt.ip.IP_PROTO_TCP
    ip = dpkt.ip.IP(src=socket.inet_aton(SENSOR), dst=socket.inet_aton(HOST), p=p, data=data)
    ip.mf = mf
    ip.len = len(bytes(ip))
    return ip


def _ether(ip: dpkt.Packet, *, vlan: bool = False) -> bytes:
    eth = dpkt.ethernet.Ethernet(
        src=b"\x60\x76\x88\x00\x00\x01", dst=b"\xff" * 6, type=dpkt.ethernet.ETH_TYPE_IP, data=ip
    )
    frame = bytes(eth)
    if vlan:  # insert an 802.1Q tag (TPID 0x8100, VLAN 42) before the EtherType
        frame = frame[:12] + struct.pack(">HH", 0x8100, 42) + frame[12:]
    return frame


def _arp() -> bytes:
    return bytes(
        dpkt.ethernet.Ethernet(
            src=b"\x01" * 6, dst=b"\xff" * 6, type=dpkt.ethernet.ETH_TYPE_ARP, data=dpkt.arp.ARP()
        )
    )


def _sll(ip: dpkt.Packet) -> bytes:
    # Linux cooked v1: packet type, ARPHRD, address length, 8-byte address, protocol
    return struct.pack(">HHH8sH", 0, 1, 6, b"\x60\x76\x88\x00\x00\x01\x00\x00", 0x0800) + bytes(ip)


def _sll2(ip: dpkt.Packet) -> bytes:
    # Linux cooked v2: protocol, reserved, ifindex, ARPHRD, packet type, address length, address
    address = b"\x60\x76\x88\x00\x00\x01\x00\x00"
    return struct.pack(">HHIHBB8s", 0x0800, 0, 2, 1, 0, 6, address) + bytes(ip)


def _traffic(frame_of) -> tuple[list[tuple[float, bytes]], list[bytes]]:
    """A capture's records: 3 data packets, 1 position packet, and foreign traffic."""
    raw, _ = synthetic_packets(3, start_us=5_000_000, seed=21)
    data = [raw[i].tobytes() for i in range(3)]
    position = encode_position_packet(5_100_000, b"$GPRMC,000005,A,,,,,,,010126,,*00")
    records = [
        (T0 + 5.000010, frame_of(_ip(data[0], 2368, 2368))),
        (T0 + 5.001337, frame_of(_ip(data[1], 2368, 2368))),
        (T0 + 5.002000, frame_of(_ip(b"hello", 40000, 53))),  # DNS-like: another port
        (T0 + 5.002100, frame_of(_ip(b"x" * 40, 22, 50000, proto="tcp"))),  # TCP
        (T0 + 5.002200, frame_of(_ip(b"\x00" * 64, 2368, 2368, mf=1))),  # fragment
        (T0 + 5.002664, frame_of(_ip(data[2], 2368, 2368))),
        (T0 + 5.100001, frame_of(_ip(position, 8308, 8308))),
        (T0 + 5.2, frame_of(_ip(b"\x00" * 300, 2368, 2368))),  # wrong size on the data port
    ]
    return records, [*data, position]


def _write(path: Path, records, linktype: int, *, ng: bool = False, nano: bool = False) -> None:
    with path.open("wb") as f:
        if ng:
            writer = dpkt.pcapng.Writer(f, linktype=linktype)
        else:
            writer = dpkt.pcap.Writer(f, linktype=linktype, nano=nano)
        for ts, frame in records:
            writer.writepkt(frame, ts=ts)


@pytest.mark.parametrize(
    ("name", "frame_of", "linktype"),
    [
        ("ether", _ether, dpkt.pcap.DLT_EN10MB),
        ("vlan", lambda ip: _ether(ip, vlan=True), dpkt.pcap.DLT_EN10MB),
        ("sll", _sll, 113),
        ("sll2", _sll2, 276),
    ],
)
@pytest.mark.parametrize("ng", [False, True])
def test_lidar_packets_from_every_link_type(tmp_path: Path, name, frame_of, linktype, ng) -> None:
    records, expected = _traffic(frame_of)
    path = tmp_path / f"{name}.{'pcapng' if ng else 'pcap'}"
    _write(path, records, linktype, ng=ng)
    stats = PcapStats()
    packets = list(lidar_packets(path, stats=stats))
    assert [p.data for p in packets] == expected
    assert [p.port for p in packets] == [2368, 2368, 2368, 8308]
    assert stats.frames == 8 and stats.udp == 6 and stats.lidar == 4
    assert stats.non_udp == 1 and stats.fragments == 1
    assert stats.other_ports == 1 and stats.bad_length == 1
    # host_ns is the capture time; sensor_ns the packet stamp resolved against it
    assert packets[0].host_ns == (T0 + 5) * 10**9 + 10_000
    assert packets[0].sensor_ns == T0 * 10**9 + 5_000_000_000
    assert packets[3].sensor_ns == T0 * 10**9 + 5_100_000_000


def test_arp_and_ipv6_are_skipped_and_counted(tmp_path: Path) -> None:
    ip6 = dpkt.ethernet.Ethernet(
        src=b"\x01" * 6, dst=b"\x02" * 6, type=dpkt.ethernet.ETH_TYPE_IP6, data=dpkt.ip6.IP6()
    )
    records = [(T0 + 0.1, _arp()), (T0 + 0.2, bytes(ip6)), (T0 + 0.3, _ether(_ip(b"abc", 1, 2)))]
    path = tmp_path / "mixed.pcap"
    _write(path, records, dpkt.pcap.DLT_EN10MB)
    stats = PcapStats()
    datagrams = list(read_udp(path, stats))
    assert len(datagrams) == 1 and datagrams[0].payload == b"abc"
    assert (datagrams[0].src, datagrams[0].dst, datagrams[0].sport, datagrams[0].dport) == (
        SENSOR,
        HOST,
        1,
        2,
    )
    assert stats.non_ipv4 == 2 and stats.frames == 3


def test_nanosecond_pcap_keeps_nanoseconds(tmp_path: Path) -> None:
    from decimal import Decimal

    path = tmp_path / "nano.pcap"
    frame = _ether(_ip(b"abc", 1, 2))
    with path.open("wb") as f:
        writer = dpkt.pcap.Writer(f, nano=True)
        writer.writepkt(frame, ts=Decimal(T0) + Decimal("0.123456789"))
    (datagram,) = read_udp(path)
    assert datagram.ts_ns == T0 * 10**9 + 123_456_789


def test_snap_length_truncation_and_cut_file(tmp_path: Path) -> None:
    records, _ = _traffic(_ether)
    path = tmp_path / "cut.pcap"
    _write(path, records, dpkt.pcap.DLT_EN10MB)
    blob = path.read_bytes()
    path.write_bytes(blob[:-150])  # the last record loses its end
    stats = PcapStats()
    packets = list(lidar_packets(path, stats=stats))
    assert len(packets) == 4  # everything before the damage survives
    assert stats.truncated + int(stats.file_truncated) >= 1


def test_frames_cut_by_the_snap_length_are_counted(tmp_path: Path) -> None:
    raw, _ = synthetic_packets(2, seed=3)
    whole = _ether(_ip(raw[0].tobytes(), 2368, 2368))
    records = [(T0 + 1.0, whole[:600]), (T0 + 1.001, _ether(_ip(raw[1].tobytes(), 2368, 2368)))]
    path = tmp_path / "snap.pcap"
    _write(path, records, dpkt.pcap.DLT_EN10MB)
    stats = PcapStats()
    packets = list(lidar_packets(path, stats=stats))
    assert [p.data for p in packets] == [raw[1].tobytes()]
    assert stats.truncated == 1 and stats.frames == 2


def test_not_a_capture_is_a_typed_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("not a capture\n")
    with pytest.raises(PcapError, match=r"notes\.txt"):
        list(read_udp(path))
    with pytest.raises(PcapError, match=r"missing\.pcap"):
        list(read_udp(tmp_path / "missing.pcap"))
    empty = tmp_path / "empty.pcap"
    empty.write_bytes(b"")
    with pytest.raises(PcapError, match=r"empty\.pcap"):
        list(read_udp(empty))
