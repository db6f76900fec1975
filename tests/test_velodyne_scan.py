"""Scan assembly at a cut angle."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.messages import LidarPacket
from drivers.velodyne import ScanAssembler
from drivers.velodyne.synthetic import synthetic_packets


def _first_azimuth_deg(packet: LidarPacket) -> float:
    return int.from_bytes(packet.data[2:4], "little") / 100.0


def _stream(n: int, start_deg: float) -> list[LidarPacket]:
    raw, stamps = synthetic_packets(n, start_azimuth_deg=start_deg, seed=0)
    return [
        LidarPacket(int(s) * 1000, int(s) * 1000, raw[i].tobytes()) for i, s in enumerate(stamps)
    ]


@pytest.mark.parametrize("cut_deg", [0.0, 90.0, 271.5])
def test_rotations_start_past_the_cut_angle(cut_deg: float) -> None:
    packets = _stream(400, start_deg=10.0)  # 400 packets at 600 rpm: ~5.3 rotations
    assembler = ScanAssembler(cut_angle_deg=cut_deg)
    rotations = []
    for packet in packets:
        rotations.extend(assembler.push(packet))
    rotations.extend(assembler.flush())
    assert sum(len(r) for r in rotations) == len(packets)
    assert [p for r in rotations for p in r] == packets
    full = rotations[1:-1]
    assert len(full) >= 4
    for rotation in full:
        first = (_first_azimuth_deg(rotation[0]) - cut_deg) % 360.0
        last = (_first_azimuth_deg(rotation[-1]) - cut_deg) % 360.0
        assert first < 5.0  # the first packet is the first past the cut
        assert last > 355.0  # the previous rotation ended just before it
        assert 74 <= len(rotation) <= 77  # 754 packets/s / 10 Hz


def test_backward_jitter_does_not_cut_and_non_data_is_ignored() -> None:
    packets = _stream(30, start_deg=100.0)
    jitter = bytearray(packets[10].data)
    jitter[2:4] = (int.from_bytes(jitter[2:4], "little") - 700).to_bytes(2, "little")
    stream = [*packets[:10], LidarPacket(0, 0, bytes(jitter)), *packets[10:]]
    stream.insert(5, LidarPacket(0, 0, b"\x00" * 512, port=8308))
    assembler = ScanAssembler(cut_angle_deg=0.0)
    assert all(assembler.push(p) == [] for p in stream)
    assert assembler.ignored == 1
    (rest,) = assembler.flush()
    assert len(rest) == 31
    assert assembler.flush() == []


def test_cut_angle_wraps() -> None:
    assert ScanAssembler(cut_angle_deg=-90.0).cut_cdeg == 27000
    assert ScanAssembler(cut_angle_deg=360.0).cut_cdeg == 0
    assert np.isclose(ScanAssembler(cut_angle_deg=12.34).cut_cdeg, 1234)
