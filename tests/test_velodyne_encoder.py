"""Laser tables, the packet encoder, hour resolution and position packets."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.messages import LidarPacket
from drivers.velodyne import (
    PACKET_SIZE,
    RETURN_DUAL,
    EncodeError,
    PacketError,
    PpsStatus,
    UnknownModelError,
    VelodyneDecoder,
    encode_data_packets,
    encode_position_packet,
    packet_time_ns,
    parse_position_packet,
    table_for,
)
from drivers.velodyne.encoder import HOUR_NS, PACKET_DTYPE

T0 = 1_781_000_000_000_000_000  # 2026-06-09, an arbitrary UTC epoch in ns


@pytest.mark.parametrize(("model", "lasers"), [("VLP-16", 16), ("VLP-32C", 32), ("HDL-32E", 32)])
def test_tables_rank_rings_by_elevation(model: str, lasers: int) -> None:
    table = table_for(model)
    assert table.n_lasers == lasers
    assert sorted(table.ring.tolist()) == list(range(lasers))
    by_ring = np.asarray(table.elevation_deg)[np.argsort(table.ring)]
    assert np.all(np.diff(by_ring) > 0)
    assert len(table.channel_time_us) == 32


def test_vlp16_firing_sequence_timing() -> None:
    table = table_for("VLP-16")
    assert table.channel_time_us[1] == pytest.approx(2.304)
    assert table.channel_time_us[16] == pytest.approx(55.296)
    assert table.block_us == pytest.approx(110.592)
    assert table.vert_offset_m[0] == pytest.approx(0.0112, abs=1e-4)


def test_unknown_model_is_a_typed_error() -> None:
    with pytest.raises(UnknownModelError, match="VLP-16"):
        table_for("HDL-64E")


def test_encoder_layout_follows_the_manual() -> None:
    rng = np.random.default_rng(3)
    azimuth = rng.integers(0, 36000, (3, 12)).astype(np.uint16)
    distance = rng.integers(0, 65536, (3, 12, 32)).astype(np.uint16)
    reflectivity = rng.integers(0, 256, (3, 12, 32)).astype(np.uint8)
    stamps = np.array([0, 1234567, 3_599_999_999], dtype=np.uint32)
    raw = encode_data_packets(azimuth, distance, reflectivity, stamps, return_mode=RETURN_DUAL)
    assert raw.shape == (3, PACKET_SIZE) and raw.dtype == np.uint8
    packet = raw[1].tobytes()
    assert packet[0:2] == b"\xff\xee" and packet[100:102] == b"\xff\xee"
    assert int.from_bytes(packet[2:4], "little") == azimuth[1, 0]
    assert int.from_bytes(packet[104:106], "little") == distance[1, 1, 0]
    assert packet[106] == reflectivity[1, 1, 0]
    assert int.from_bytes(packet[1200:1204], "little") == 1234567
    assert packet[1204] == 0x39 and packet[1205] == 0x22
    fields = raw.view(PACKET_DTYPE).reshape(3)
    np.testing.assert_array_equal(fields["blocks"]["azimuth"], azimuth)
    np.testing.assert_array_equal(fields["blocks"]["channels"]["distance"], distance)
    np.testing.assert_array_equal(fields["blocks"]["channels"]["reflectivity"], reflectivity)


def test_encoder_round_trip_through_the_decoder() -> None:
    azimuth = np.full((1, 12), 9000, np.uint16)  # 90 degrees: beam along -y
    distance = np.zeros((1, 12, 32), np.uint16)
    distance[0, 0, 1] = 5000  # laser 1 (+1 degree) at 10 m
    reflectivity = np.full((1, 12, 32), 77, np.uint8)
    raw = encode_data_packets(azimuth, distance, reflectivity, np.array([10], np.uint32))
    cloud = VelodyneDecoder("VLP-16").decode([LidarPacket(T0, T0, raw[0].tobytes())])
    assert len(cloud) == 1
    el = np.radians(1.0)
    assert cloud.x[0] == pytest.approx(0.0, abs=1e-4)
    assert cloud.y[0] == pytest.approx(-10.0 * np.cos(el), abs=1e-4)
    assert cloud.z[0] == pytest.approx(10.0 * np.sin(el) + table_for("VLP-16").vert_offset_m[1])
    assert cloud.intensity[0] == 77 and cloud.ring[0] == 8
    assert cloud.t_ns[0] == T0 + 2304


def test_encoder_rejects_bad_shapes_and_ranges() -> None:
    ok_d = np.zeros((1, 12, 32), np.uint16)
    ok_r = np.zeros((1, 12, 32), np.uint8)
    with pytest.raises(EncodeError):
        encode_data_packets(np.zeros((1, 11), np.uint16), ok_d, ok_r, np.zeros(1))
    with pytest.raises(EncodeError):
        encode_data_packets(np.full((1, 12), 36000), ok_d, ok_r, np.zeros(1))
    with pytest.raises(EncodeError):
        encode_data_packets(np.zeros((1, 12)), ok_d, ok_r, np.array([3_600_000_000]))


def test_packet_time_resolves_the_nearest_hour() -> None:
    hour_start = (T0 // HOUR_NS) * HOUR_NS
    # mid-hour: same hour
    assert packet_time_ns(1_000_000, hour_start + 1_000_500_000) == hour_start + 1_000_000_000
    # host just after the hour, packet stamped just before it: previous hour
    assert packet_time_ns(3_599_999_000, hour_start + 2_000) == hour_start - 1_000_000
    # host just before the hour, packet stamped just after it: next hour
    assert packet_time_ns(500, hour_start - 1_000) == hour_start + 500_000
    stamps = np.array([3_599_999_000, 500], np.int64)
    hosts = np.array([hour_start + 2_000, hour_start - 1_000], np.int64)
    result = packet_time_ns(stamps, hosts)
    assert result.dtype == np.int64
    np.testing.assert_array_equal(result, [hour_start - 1_000_000, hour_start + 500_000])


def test_position_packet_round_trip() -> None:
    nmea = b"$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
    data = encode_position_packet(2_000_123, nmea + b"\r\n", pps_status=2)
    assert len(data) == 512
    assert int.from_bytes(data[198:202], "little") == 2_000_123
    packet = parse_position_packet(data)
    assert packet.timestamp_us == 2_000_123
    assert packet.pps_status is PpsStatus.LOCKED
    assert packet.nmea == nmea
    empty = parse_position_packet(encode_position_packet(5, b"", pps_status=0))
    assert empty.nmea == b"" and empty.pps_status is PpsStatus.ABSENT


@pytest.mark.parametrize(
    "damage",
    [
        lambda d: d[:511],
        lambda d: d[:202] + b"\x07" + d[203:],
        lambda d: d[:206] + b"GPRMC" + d[211:],
        lambda d: d[:198] + b"\xff\xff\xff\xff" + d[202:],
    ],
)
def test_position_packet_garbage_is_a_typed_error(damage) -> None:
    data = encode_position_packet(1, b"$GPRMC,1*00", pps_status=1)
    with pytest.raises(PacketError):
        parse_position_packet(damage(data))
