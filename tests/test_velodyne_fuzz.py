"""Hypothesis fuzzing of every Velodyne/pcap parser: random bytes, truncations, bit flips and wrong
lengths. No exception escapes other than the documented typed ones, and bad input is counted.

Budgets: decode 10,000 cases, parse_position_packet 10,000, the pcap reader 10,000."""

from __future__ import annotations

import tempfile
from pathlib import Path

import dpkt
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.messages import LidarPacket
from drivers.pcap import PcapError, PcapStats, lidar_packets
from drivers.velodyne import (
    PacketError,
    ScanAssembler,
    VelodyneDecoder,
    encode_position_packet,
    parse_position_packet,
)
from drivers.velodyne.synthetic import synthetic_packets

FUZZ = {"derandomize": True, "deadline": None, "suppress_health_check": list(HealthCheck)}
RAW, STAMPS = synthetic_packets(8, seed=31, empty_fraction=0.05)
VALID = [RAW[i].tobytes() for i in range(8)]
HOST_NS = 1_781_002_800_000_000_000


def _flip(data: bytes, seed: int, n_bits: int) -> bytes:
    """``data`` with ``n_bits`` bits flipped at seeded random positions."""
    out = np.frombuffer(data, dtype=np.uint8).copy()
    bits = np.random.default_rng(seed).integers(0, len(out) * 8, n_bits)
    np.bitwise_xor.at(out, bits // 8, (1 << (bits % 8)).astype(np.uint8))
    return out.tobytes()


def _check_decode(payloads: list[bytes]) -> None:
    decoder = VelodyneDecoder("VLP-16")
    assembler = ScanAssembler()
    packets = [LidarPacket(HOST_NS, HOST_NS + 1000 * i, p) for i, p in enumerate(payloads)]
    assembled = 0
    for packet in packets:
        assembled += sum(len(r) for r in assembler.push(packet))
    cloud = decoder.decode(packets)
    c = decoder.counters
    assert c.packets == len(payloads)
    assert c.decoded + c.bad_length + c.bad_flag + c.position_packets == c.packets
    assert c.bad_length == sum(len(p) not in (1206, 512) for p in payloads)
    assert c.points == len(cloud)
    n = len(cloud)
    for name in ("y", "z", "intensity", "ring", "t_ns", "azimuth_deg", "return_index"):
        assert len(getattr(cloud, name)) == n
    assert np.all(np.isfinite(cloud.x)) and np.all(cloud.ring < 16)
    assert np.all((cloud.azimuth_deg >= 0) & (cloud.azimuth_deg < 360))
    r = np.sqrt(cloud.x.astype(np.float64) ** 2 + cloud.y**2 + cloud.z**2)
    assert np.all(r < 131.0)
    assert np.all((cloud.t_ns >= HOST_NS) & (cloud.t_ns < HOST_NS + 10_000_000))
    assembled += sum(len(r) for r in assembler.flush())
    assert assembled + assembler.ignored == len(payloads)


def _noise(seed: int, size: int) -> bytes:
    """Seeded uniform random bytes: hypothesis picks seed and size (cheaper than drawing 1206
    bytes one by one, and still derandomised)."""
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


@settings(max_examples=1500, **FUZZ)
@given(st.lists(st.binary(max_size=64), min_size=1, max_size=3))
def test_decode_short_random_bytes(payloads: list[bytes]) -> None:
    _check_decode(payloads)


@settings(max_examples=2000, **FUZZ)
@given(st.lists(st.tuples(st.integers(0, 2**32), st.integers(0, 1400)), min_size=1, max_size=3))
def test_decode_random_bytes(specs: list[tuple[int, int]]) -> None:
    _check_decode([_noise(seed, size) for seed, size in specs])


@settings(max_examples=2500, **FUZZ)
@given(st.lists(st.integers(0, 2**32), min_size=1, max_size=3), st.integers(0, 12))
def test_decode_random_packets_of_the_right_length(seeds: list[int], good_flags: int) -> None:
    # random 1206-byte packets whose first blocks carry valid flags, so the geometry path runs
    # on garbage azimuths, distances, stamps and factory bytes
    payloads = []
    for seed in seeds:
        b = bytearray(_noise(seed, 1206))
        for k in range(good_flags):
            b[100 * k : 100 * k + 2] = b"\xff\xee"
        payloads.append(bytes(b))
    _check_decode(payloads)


@settings(max_examples=2500, **FUZZ)
@given(st.integers(0, 7), st.integers(0, 2**32), st.integers(1, 12))
def test_decode_bit_flips(index: int, seed: int, n_bits: int) -> None:
    _check_decode([VALID[index], _flip(VALID[(index + 1) % 8], seed, n_bits)])


@settings(max_examples=1500, **FUZZ)
@given(st.integers(0, 7), st.integers(0, 1300), st.binary(max_size=100))
def test_decode_truncations_and_wrong_lengths(index: int, cut: int, tail: bytes) -> None:
    _check_decode([VALID[index][:cut] + tail, VALID[(index + 3) % 8]])


POSITION = encode_position_packet(
    123_456_789, b"$GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010126,,*6A\r\n"
)


def _check_position(data: bytes) -> None:
    try:
        packet = parse_position_packet(data)
    except PacketError:
        return
    assert 0 <= packet.timestamp_us < 3_600_000_000
    assert packet.nmea == b"" or packet.nmea.startswith(b"$")


@settings(max_examples=4000, **FUZZ)
@given(st.binary(min_size=0, max_size=600))
def test_position_random_bytes(data: bytes) -> None:
    _check_position(data)


@settings(max_examples=4000, **FUZZ)
@given(st.integers(0, 2**32), st.integers(1, 8))
def test_position_bit_flips(seed: int, n_bits: int) -> None:
    _check_position(_flip(POSITION, seed, n_bits))


@settings(max_examples=2000, **FUZZ)
@given(st.integers(0, 600), st.binary(max_size=40))
def test_position_truncations(cut: int, tail: bytes) -> None:
    _check_position(POSITION[:cut] + tail)


def _capture(ng: bool) -> bytes:
    import io
    import socket

    buf = io.BytesIO()
    writer = dpkt.pcapng.Writer(buf) if ng else dpkt.pcap.Writer(buf)
    for i in range(3):
        udp = dpkt.udp.UDP(sport=2368, dport=2368, data=VALID[i])
        udp.ulen = 8 + len(VALID[i])
        src, dst = socket.inet_aton("192.168.1.201"), socket.inet_aton("192.168.1.2")
        ip = dpkt.ip.IP(src=src, dst=dst, p=17, data=udp)
        ip.len = len(bytes(ip))
        eth = dpkt.ethernet.Ethernet(src=b"\x01" * 6, dst=b"\x02" * 6, data=ip)
        writer.writepkt(bytes(eth), ts=1_781_002_800 + i * 0.001)
    return buf.getvalue()


CAPTURES = {False: _capture(False), True: _capture(True)}
_DIR = tempfile.TemporaryDirectory(prefix="edge-pcap-fuzz-")
FUZZ_FILE = Path(_DIR.name) / "fuzz.pcap"


def _check_pcap(blob: bytes) -> None:
    FUZZ_FILE.write_bytes(blob)
    stats = PcapStats()
    try:
        packets = list(lidar_packets(FUZZ_FILE, stats=stats))
    except PcapError as exc:
        assert "fuzz.pcap" in str(exc)
        return
    assert stats.udp == stats.frames - stats.skipped
    assert len(packets) == stats.lidar <= stats.udp
    assert stats.udp == stats.lidar + stats.other_ports + stats.bad_length
    assert all(len(p.data) in (1206, 512) for p in packets)


@settings(max_examples=3000, **FUZZ)
@given(
    st.sampled_from([b"\xd4\xc3\xb2\xa1", b"\x0a\x0d\x0d\x0a", b"\x4d\x3c\xb2\xa1", b""]),
    st.integers(0, 2**32),
    st.integers(0, 600),
)
def test_pcap_random_bytes(magic: bytes, seed: int, size: int) -> None:
    _check_pcap(magic + _noise(seed, size))


@settings(max_examples=4000, **FUZZ)
@given(st.booleans(), st.integers(0, 2**32), st.integers(1, 10))
def test_pcap_bit_flips(ng: bool, seed: int, n_bits: int) -> None:
    _check_pcap(_flip(CAPTURES[ng], seed, n_bits))


@settings(max_examples=3000, **FUZZ)
@given(st.booleans(), st.integers(0, 4000), st.binary(max_size=64))
def test_pcap_truncations(ng: bool, cut: int, tail: bytes) -> None:
    _check_pcap(CAPTURES[ng][:cut] + tail)
