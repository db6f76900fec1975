"""Xsens Xbus / MTData2: MT Manager's decodes of real MTi-300 payloads, every number format
and frame flag, framing and resynchronisation, the IMU table."""

from __future__ import annotations

import csv
import json
import re
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.messages import XbusMessage
from drivers.xsens import (
    IMU_CSV_COLUMNS,
    MID_MTDATA2,
    CoordFrame,
    ImuDecoder,
    NumberFormat,
    XbusFramer,
    Xdi,
    XsensError,
    XsensFrameError,
    XsensTimeError,
    decode_floats,
    decode_mtdata2,
    encode_acceleration,
    encode_float_item,
    encode_floats,
    encode_mtdata2,
    encode_packet_counter,
    encode_quaternion,
    encode_rate_of_turn,
    encode_sample_time_fine,
    encode_status_word,
    encode_utc_time,
    imu_rows,
    mtdata2_frame,
    parse_frame,
    read_xbus_log,
    write_imu_csv,
    xbus_frame,
    xbus_message,
)

VECTORS = "xsens_mtdata2_vectors.json"

# MT Manager's item names -> MtData2 fields.
_FIELDS = {
    "PacketCounter": "packet_counter",
    "SampleTimeFine": "sample_time_fine",
    "Quaternion": "quaternion",
    "Acceleration": "acceleration",
    "DeltaV": "delta_v",
    "FreeAcceleration": "free_acceleration",
    "RateOfTurn": "rate_of_turn",
    "DeltaQ": "delta_q",
    "MagneticField": "magnetic_field",
    "BaroPressure": "pressure_pa",
    "StatusWord": "status_word",
    "Temperature": "temperature_c",
}
_ITEM = re.compile(r"\((\w+)((?:\|\w+)*), (\d+) bytes, (\([^)]*\)|[^)]*)\)")


def _mt_manager_items(text: str) -> list[tuple[str, list[str], int, list[str]]]:
    """(name, flags, size, printed values) for each item of an MT Manager decode."""
    items = []
    for name, flags, size, value in _ITEM.findall(text):
        value = value.strip("()")
        printed = [part.split(":")[-1].strip() for part in value.split(",")]
        items.append((name, [f for f in flags.split("|") if f], int(size), printed))
    return items


def _vectors(testdata: Path) -> list[dict[str, str]]:
    return json.loads((testdata / VECTORS).read_text())["vectors"]


def _assert_matches_mt_manager(data: object, text: str) -> None:
    items = _mt_manager_items(text)
    assert len(items) >= 4
    for name, flags, size, printed in items:
        value = getattr(data, _FIELDS[name])
        if name == "StatusWord":
            assert [f"{value:032b}"] == printed
        elif name in ("PacketCounter", "SampleTimeFine", "BaroPressure"):
            assert [str(value)] == printed
        else:
            values = value if isinstance(value, tuple) else (value,)
            assert [f"{x:.8f}" for x in values] == printed, name
            assert len(values) * 4 == size  # all Float32 in these vectors
            assert data.formats[_FIELDS[name]] is NumberFormat.FLOAT32
            if "ENU" in flags:
                assert data.frames[_FIELDS[name]] is CoordFrame.ENU


def test_mt_manager_vectors_decode_exactly_from_payload(testdata: Path) -> None:
    for vec in _vectors(testdata):
        data = decode_mtdata2(bytes.fromhex(vec["mtdata2_payload_hex"]))
        assert data.skipped == {}
        _assert_matches_mt_manager(data, vec["mt_manager_decoded"])


def test_mt_manager_vectors_decode_exactly_from_frame(testdata: Path) -> None:
    for vec in _vectors(testdata):
        raw = bytes.fromhex(vec["xbus_frame_hex"])
        frame = parse_frame(raw)
        assert (frame.bid, frame.mid) == (0xFF, MID_MTDATA2)
        assert frame.payload == bytes.fromhex(vec["mtdata2_payload_hex"])
        assert xbus_frame(MID_MTDATA2, frame.payload) == raw
        _assert_matches_mt_manager(decode_mtdata2(frame.payload), vec["mt_manager_decoded"])


def test_framer_finds_vectors_in_garbage_and_split_reads(testdata: Path) -> None:
    frames = [bytes.fromhex(v["xbus_frame_hex"]) for v in _vectors(testdata)]
    garbage = b"\xfa\x00\x36\x05" + b"\x01\xfa\xff\x36\x02\x00" + b"\x00\xfa"
    stream = garbage + b"".join(f + garbage[: k % len(garbage)] for k, f in enumerate(frames))
    for piece in (1, 3, 64, len(stream)):
        framer = XbusFramer()
        got: list[bytes] = []
        for i in range(0, len(stream), piece):
            got += framer.feed(stream[i : i + piece])
        framer.flush()
        assert got == frames, piece
        c = framer.counters
        assert sum(map(len, got)) + c["garbage_bytes"] + c["bad_bid"] + c["checksum"] + c[
            "oversize"
        ] == len(stream)
        assert c["bad_bid"] >= 1 and c["checksum"] >= 1


# --------------------------------------------------------------------------- number formats

_RESOLUTION = {
    NumberFormat.FLOAT32: None,
    NumberFormat.FP1220: 2.0**-21,
    NumberFormat.FP1632: 2.0**-33,
    NumberFormat.FLOAT64: 0.0,
}
_FLOAT_GROUPS = [
    Xdi.TEMPERATURE,
    Xdi.QUATERNION,
    Xdi.ROTATION_MATRIX,
    Xdi.EULER_ANGLES,
    Xdi.DELTA_V,
    Xdi.ACCELERATION,
    Xdi.FREE_ACCELERATION,
    Xdi.ACCELERATION_HR,
    Xdi.ALTITUDE_ELLIPSOID,
    Xdi.POSITION_ECEF,
    Xdi.LAT_LON,
    Xdi.RATE_OF_TURN,
    Xdi.DELTA_Q,
    Xdi.RATE_OF_TURN_HR,
    Xdi.MAGNETIC_FIELD,
    Xdi.VELOCITY_XYZ,
]
_COMPONENTS = {Xdi.TEMPERATURE: 1, Xdi.ALTITUDE_ELLIPSOID: 1, Xdi.LAT_LON: 2, Xdi.QUATERNION: 4}
_COMPONENTS |= {Xdi.DELTA_Q: 4, Xdi.ROTATION_MATRIX: 9}


def test_fixed_point_layouts_by_hand() -> None:
    # FP12.20: int32 of value * 2^20. FP16.32: 32-bit fraction first, then the int16 part.
    assert encode_floats([1.0], NumberFormat.FP1220) == bytes.fromhex("00100000")
    assert encode_floats([-1.5], NumberFormat.FP1632) == bytes.fromhex("80000000fffe")
    assert encode_floats([2.25], NumberFormat.FP1632) == bytes.fromhex("400000000002")
    assert decode_floats(bytes.fromhex("80000000fffe"), NumberFormat.FP1632)[0] == -1.5
    assert decode_floats(bytes.fromhex("fff00000"), NumberFormat.FP1220)[0] == -1.0
    with pytest.raises(XsensError):
        encode_floats([4096.0], NumberFormat.FP1220)


@given(
    group=st.sampled_from(_FLOAT_GROUPS),
    fmt=st.sampled_from(list(NumberFormat)),
    frame=st.sampled_from(list(CoordFrame)),
    data=st.data(),
)
@settings(max_examples=400, derandomize=True, deadline=None)
def test_round_trip_every_format_and_frame(
    group: Xdi, fmt: NumberFormat, frame: CoordFrame, data: st.DataObject
) -> None:
    n = _COMPONENTS.get(group, 3)
    values = data.draw(st.lists(st.floats(-2000.0, 2000.0), min_size=n, max_size=n))
    xdi, raw = encode_float_item(group, values, fmt, frame)
    assert xdi == group | frame | fmt
    decoded = decode_mtdata2(encode_mtdata2([encode_packet_counter(7), (xdi, raw)]))
    assert decoded.skipped == {} and decoded.packet_counter == 7
    (name,) = decoded.formats
    assert decoded.formats[name] is fmt and decoded.frames[name] is frame
    got = getattr(decoded, name)
    if isinstance(got, float):
        flat = [got]
    elif name == "rotation_matrix":  # rows back to the wire's column-major order
        flat = [got[r][c] for c in range(3) for r in range(3)]
    else:
        flat = list(got)
    tol = _RESOLUTION[fmt]
    for want, have in zip(values, flat, strict=True):
        if tol is None:
            assert have == struct.unpack(">f", struct.pack(">f", want))[0]
        else:
            assert abs(have - want) <= tol


def test_integer_items_and_utc_time_round_trip() -> None:
    t_ns = 1_700_000_123_456_789_012
    payload = encode_mtdata2(
        [
            encode_packet_counter(70_000),  # wraps at 2^16
            encode_sample_time_fine(123_456),
            encode_status_word(0x00400003),
            encode_utc_time(t_ns),
            encode_quaternion((1.0, 0.0, 0.0, 0.0), NumberFormat.FP1632, CoordFrame.NED),
        ]
    )
    data = decode_mtdata2(payload)
    assert data.packet_counter == 70_000 - 65_536
    assert data.sample_time_fine == 123_456 and data.status_word == 0x00400003
    assert data.utc_ns == t_ns and data.utc_valid
    assert data.quaternion == (1.0, 0.0, 0.0, 0.0) and data.frames["quaternion"] is CoordFrame.NED


def test_unknown_and_bad_items_are_counted_not_fatal() -> None:
    payload = (
        encode_mtdata2(
            [
                (0x7777, b"\x00\x01"),  # unknown XDI
                (int(Xdi.ACCELERATION), b"\x00" * 8),  # Float32 vector of 8 bytes: bad size
                (int(Xdi.RATE_OF_TURN) | 0xC, b"\x00" * 12),  # frame bits 0xC: undefined
                encode_packet_counter(5),
            ]
        )
        + b"\x80\x20\x0c\x00"
    )  # truncated last item
    data = decode_mtdata2(payload)
    assert data.packet_counter == 5 and data.acceleration is None
    assert data.skipped == {"unknown_xdi": 2, "bad_size": 1, "truncated": 1}
    assert 0x7777 in data.unknown_xdis


def test_extended_length_frame() -> None:
    items = [encode_acceleration((0.1 * k, 0.2, 9.81)) for k in range(20)]  # 300-byte payload
    payload = encode_mtdata2(items)
    assert len(payload) == 300
    frame = xbus_frame(MID_MTDATA2, payload)
    assert frame[3] == 0xFF and frame[4:6] == (300).to_bytes(2, "big")
    assert parse_frame(frame).payload == payload
    framer = XbusFramer()
    assert framer.feed(b"\x00" + frame[:100]) == [] and framer.feed(frame[100:]) == [frame]


@pytest.mark.parametrize(
    "bad",
    [
        b"",
        b"\xfa\xff\x36",
        b"\xfb\xff\x36\x00\xcb",
        b"\xfa\xff\x36\x00\xcc",
        b"\xfa\xff\x36\x01\xca",
    ],
)
def test_parse_frame_rejects(bad: bytes) -> None:
    with pytest.raises(XsensFrameError):
        parse_frame(bad)


def test_framer_rejects_oversize_and_other_bus_ids() -> None:
    ok = mtdata2_frame([encode_packet_counter(1)])
    other_bid = xbus_frame(MID_MTDATA2, encode_mtdata2([encode_packet_counter(2)]), bid=0x01)
    framer = XbusFramer(max_payload=64)
    big = xbus_frame(MID_MTDATA2, bytes(100))
    assert framer.feed(big + other_bid + ok) == [ok]
    assert framer.counters["oversize"] == 1 and framer.counters["bad_bid"] == 1
    assert XbusFramer(bid=None).feed(other_bid) == [other_bid]


# --------------------------------------------------------------------------- messages, imu.csv


def test_xbus_message_takes_valid_utc_as_sensor_time() -> None:
    t = 1_650_000_000_250_000_000
    with_utc = mtdata2_frame([encode_utc_time(t), encode_packet_counter(1)])
    invalid_utc = mtdata2_frame([encode_utc_time(t, flags=0), encode_packet_counter(1)])
    assert xbus_message(with_utc, 99).sensor_ns == t
    assert xbus_message(invalid_utc, 99).sensor_ns == 99
    assert xbus_message(b"\xfa\xff\x36\x00\x00", 98).sensor_ns == 98  # bad checksum: host


def test_imu_rows_and_csv(testdata: Path, tmp_path: Path) -> None:
    frames = [bytes.fromhex(v["xbus_frame_hex"]) for v in _vectors(testdata)]
    messages = [XbusMessage(1000 + k, 2000 + k, f) for k, f in enumerate(frames)]
    messages.append(XbusMessage(5000, 5000, xbus_frame(0x3E, b"")))  # WakeUp: not IMU data
    messages.append(XbusMessage(5001, 5001, b"\xfa\xff\x36\x00\x00"))
    decoder = ImuDecoder()
    rows = list(imu_rows(messages, decoder))
    assert len(rows) == len(frames)
    assert decoder.counters["other_mid"] == 1 and decoder.counters["bad_frame"] == 1
    path = tmp_path / "imu.csv"
    assert write_imu_csv(rows, path) == len(rows)
    with path.open() as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == IMU_CSV_COLUMNS
    assert table[0]["t_ns"] == "2000" and table[0]["packet_counter"] == "42581"
    assert float(table[0]["az"]) == pytest.approx(9.82217598, abs=5e-9)
    assert float(table[0]["gx"]) == pytest.approx(-0.00541657, abs=5e-9)
    assert table[-1]["ax"] == "" and table[-1]["qw"] != ""  # vector 6 has no acceleration


def test_simulator_style_frame_to_row() -> None:
    frame = mtdata2_frame(
        [
            encode_packet_counter(3),
            encode_sample_time_fine(40),
            encode_quaternion((0.5, 0.5, 0.5, 0.5)),
            encode_acceleration((0.0, 0.0, 9.81), NumberFormat.FLOAT64),
            encode_rate_of_turn((0.01, -0.02, 0.5), NumberFormat.FP1632),
        ]
    )
    (row,) = imu_rows([XbusMessage(10, 11, frame)])
    assert row.quaternion == (0.5, 0.5, 0.5, 0.5) and row.acceleration == (0.0, 0.0, 9.81)
    assert row.rate_of_turn == pytest.approx((0.01, -0.02, 0.5), abs=2.0**-33)
    assert (row.packet_counter, row.sample_time_fine, row.t_ns) == (3, 40, 11)


def test_read_xbus_log_places_frames_in_time() -> None:
    t0 = 1_700_000_000_000_000_000
    stf0 = 2**32 - 150  # SampleTimeFine wraps during the log
    frames = []
    for k in range(6):
        items = [encode_packet_counter(k), encode_sample_time_fine(stf0 + 100 * k)]
        if k == 2:
            items.append(encode_utc_time(t0 + 2 * 10_000_000))
        frames.append(mtdata2_frame(items))
    log = b"\x00\xfa" + b"".join(frames) + xbus_frame(0x3E, b"")  # garbage, frames, WakeUp
    framer = XbusFramer()
    messages = read_xbus_log(log, framer=framer)
    assert [m.frame for m in messages[:6]] == frames
    assert [m.sensor_ns for m in messages[:6]] == [t0 + k * 10_000_000 for k in range(6)]
    assert messages[6].sensor_ns == messages[5].sensor_ns  # no time: the one before
    assert all(m.host_ns == m.sensor_ns for m in messages)
    assert framer.counters["garbage_bytes"] == 1 and framer.counters["bad_bid"] == 1
    no_utc = b"".join(frames[:2])
    with pytest.raises(XsensTimeError):
        read_xbus_log(no_utc)
    assert [m.sensor_ns for m in read_xbus_log(no_utc, start_ns=5)] == [5, 5 + 10_000_000]


def bench() -> None:
    """Prints Xbus framing + MTData2 decoding throughput (not a test)."""
    import time

    frame = mtdata2_frame(
        [
            encode_packet_counter(1),
            encode_sample_time_fine(2),
            encode_quaternion((1.0, 0.0, 0.0, 0.0)),
            encode_acceleration((0.0, 0.0, 9.81)),
            encode_rate_of_turn((0.0, 0.0, 0.1)),
            encode_status_word(3),
        ]
    )
    stream = frame * 20_000
    t0 = time.perf_counter()
    framer = XbusFramer()
    frames = [f for i in range(0, len(stream), 4096) for f in framer.feed(stream[i : i + 4096])]
    t1 = time.perf_counter()
    for f in frames:
        decode_mtdata2(parse_frame(f).payload)
    t2 = time.perf_counter()
    n = len(frames)
    print(f"XbusFramer: {n / (t1 - t0):.0f} frames/s ({len(stream) / (t1 - t0) / 1e6:.1f} MB/s)")
    print(f"parse_frame + decode_mtdata2: {n / (t2 - t1):.0f} frames/s")


if __name__ == "__main__":
    bench()
