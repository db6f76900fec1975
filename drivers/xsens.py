"""Xsens MTi over Xbus: framing, MTData2 encoding and decoding, and the IMU table.

Wire format (Xsens MT Low-Level Communication Protocol):

- Xbus frame: ``PRE(0xFA) BID MID LEN [EXTLEN_HI EXTLEN_LO] DATA CS``. ``LEN == 0xFF`` means the
  payload length is the big-endian uint16 that follows. The checksum makes the sum of every byte
  from BID to CS (inclusive) 0 modulo 256.
- MTData2 (MID 0x36) payload: a sequence of items ``XDI (uint16 BE) SIZE (uint8) DATA``. For the
  floating-point quantities the XDI's low nibble selects the number format (bits 0-1: 0 Float32,
  1 FP12.20, 2 FP16.32, 3 Float64) and the coordinate frame (bits 2-3: 0x0 ENU, 0x4 NED,
  0x8 NWU). Everything is big-endian. FP12.20 is an int32 scaled by 2**-20; FP16.32 is 48 bits
  sent as the 32-bit fraction (uint32) followed by the 16-bit integer part (int16).

Units, as the device outputs them: acceleration, free acceleration m/s^2; rate of turn rad/s;
delta-v m/s; delta-q unitless (w, x, y, z); quaternion (w, x, y, z) rotating sensor to the
earth frame named by the XDI (ENU by default); Euler angles degrees (roll, pitch, yaw); magnetic
field in the device's normalised units (a.u.); velocity m/s in the earth frame; latitude and
longitude degrees; altitude metres above the WGS84 ellipsoid; temperature degrees Celsius;
pressure Pa; SampleTimeFine ticks of 10 kHz (100 us); SampleTimeCoarse seconds.

Streams: ``XbusFramer`` splits bytes into frames, ``xbus_message`` is the ``make_message`` of a
live ``SerialSource``, ``read_xbus_log`` places the frames of a raw log in time, and
``imu_rows`` / ``write_imu_csv`` make imu.csv.

Error policy: ``parse_frame`` raises ``XsensFrameError`` for anything that is not one whole valid
frame. ``decode_mtdata2`` never raises: it decodes every well-formed item, and counts what it
skips in ``MtData2.skipped`` by reason (``unknown_xdi``, ``bad_size``, ``truncated``,
``bad_utc``). ``XbusFramer`` never raises and counts what it skips in ``counters``.
"""

from __future__ import annotations

import calendar
import csv
import datetime as dt
import struct
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from drivers.messages import XbusMessage

PREAMBLE = 0xFA
BID_MASTER = 0xFF
MID_MTDATA2 = 0x36
EXTENDED_LENGTH = 0xFF
MAX_PAYLOAD = 2048
SAMPLE_TIME_FINE_HZ = 10_000


class XsensError(ValueError):
    """Bad Xsens input (a frame or an item that cannot be what it claims)."""


class XsensFrameError(XsensError):
    """A byte string that is not one complete, valid Xbus frame."""


class XsensTimeError(XsensError):
    """A recorded stream whose frames cannot be placed in time (no UtcTime, no start given)."""


class NumberFormat(IntEnum):
    """XDI bits 0-1: how a floating-point quantity is encoded."""

    FLOAT32 = 0x0
    FP1220 = 0x1
    FP1632 = 0x2
    FLOAT64 = 0x3


class CoordFrame(IntEnum):
    """XDI bits 2-3: the earth-fixed frame of orientation and vector outputs."""

    ENU = 0x0
    NED = 0x4
    NWU = 0x8


class Xdi(IntEnum):
    """MTData2 data identifiers with the low nibble (format and frame) cleared."""

    TEMPERATURE = 0x0810
    UTC_TIME = 0x1010
    PACKET_COUNTER = 0x1020
    SAMPLE_TIME_FINE = 0x1060
    SAMPLE_TIME_COARSE = 0x1070
    QUATERNION = 0x2010
    ROTATION_MATRIX = 0x2020
    EULER_ANGLES = 0x2030
    BARO_PRESSURE = 0x3010
    DELTA_V = 0x4010
    ACCELERATION = 0x4020
    FREE_ACCELERATION = 0x4030
    ACCELERATION_HR = 0x4040
    ALTITUDE_ELLIPSOID = 0x5020
    POSITION_ECEF = 0x5030
    LAT_LON = 0x5040
    RATE_OF_TURN = 0x8020
    DELTA_Q = 0x8030
    RATE_OF_TURN_HR = 0x8040
    MAGNETIC_FIELD = 0xC020
    VELOCITY_XYZ = 0xD010
    STATUS_BYTE = 0xE010
    STATUS_WORD = 0xE020


# Floating-point items: XDI group -> (MtData2 field name, number of components).
_FLOAT_ITEMS: dict[int, tuple[str, int]] = {
    Xdi.TEMPERATURE: ("temperature_c", 1),
    Xdi.QUATERNION: ("quaternion", 4),
    Xdi.ROTATION_MATRIX: ("rotation_matrix", 9),
    Xdi.EULER_ANGLES: ("euler_deg", 3),
    Xdi.DELTA_V: ("delta_v", 3),
    Xdi.ACCELERATION: ("acceleration", 3),
    Xdi.FREE_ACCELERATION: ("free_acceleration", 3),
    Xdi.ACCELERATION_HR: ("acceleration_hr", 3),
    Xdi.ALTITUDE_ELLIPSOID: ("altitude_m", 1),
    Xdi.POSITION_ECEF: ("position_ecef_m", 3),
    Xdi.LAT_LON: ("lat_lon_deg", 2),
    Xdi.RATE_OF_TURN: ("rate_of_turn", 3),
    Xdi.DELTA_Q: ("delta_q", 4),
    Xdi.RATE_OF_TURN_HR: ("rate_of_turn_hr", 3),
    Xdi.MAGNETIC_FIELD: ("magnetic_field", 3),
    Xdi.VELOCITY_XYZ: ("velocity", 3),
}
_SCALAR_FLOATS = {"temperature_c", "altitude_m"}

# Integer items: exact XDI -> (field name, struct format).
_INT_ITEMS: dict[int, tuple[str, str]] = {
    Xdi.PACKET_COUNTER: ("packet_counter", ">H"),
    Xdi.SAMPLE_TIME_FINE: ("sample_time_fine", ">I"),
    Xdi.SAMPLE_TIME_COARSE: ("sample_time_coarse", ">I"),
    Xdi.BARO_PRESSURE: ("pressure_pa", ">I"),
    Xdi.STATUS_BYTE: ("status_byte", ">B"),
    Xdi.STATUS_WORD: ("status_word", ">I"),
}

_FORMAT_SIZE = {
    NumberFormat.FLOAT32: 4,
    NumberFormat.FP1220: 4,
    NumberFormat.FP1632: 6,
    NumberFormat.FLOAT64: 8,
}
_FP1632_DTYPE = np.dtype([("frac", ">u4"), ("int", ">i2")])
_UTC_STRUCT = struct.Struct(">IHBBBBBB")
UTC_FLAG_VALID_TOW = 0x01
UTC_FLAG_VALID_WNO = 0x02
UTC_FLAG_VALID_UTC = 0x04

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# --------------------------------------------------------------------------- framing


def xbus_checksum(body: bytes) -> int:
    """The checksum byte for ``body`` = BID..last data byte: makes the frame sum 0 mod 256."""
    return (-sum(body)) & 0xFF


def xbus_frame(mid: int, payload: bytes, *, bid: int = BID_MASTER) -> bytes:
    """One Xbus frame carrying ``payload``; uses the extended length form when it needs one
    (payload of 255 bytes or more)."""
    if not 0 <= mid <= 0xFF or not 0 <= bid <= 0xFF:
        raise XsensError(f"bid {bid} / mid {mid} must each fit one byte")
    n = len(payload)
    if n > 0xFFFF:
        raise XsensError(f"payload of {n} bytes exceeds the Xbus maximum of 65535")
    if n < EXTENDED_LENGTH:
        body = bytes((bid, mid, n)) + payload
    else:
        body = bytes((bid, mid, EXTENDED_LENGTH, n >> 8, n & 0xFF)) + payload
    return bytes((PREAMBLE,)) + body + bytes((xbus_checksum(body),))


@dataclass(frozen=True, slots=True)
class XbusFrame:
    """The fields of one valid Xbus frame."""

    bid: int
    mid: int
    payload: bytes


def _frame_extent(buf: bytes | bytearray, i: int) -> tuple[int, int] | None:
    """(header length, total length) of the frame whose preamble is at ``buf[i]``; None when
    the header is not complete yet."""
    if len(buf) - i < 4:
        return None
    n = buf[i + 3]
    if n != EXTENDED_LENGTH:
        return 4, 4 + n + 1
    if len(buf) - i < 6:
        return None
    n = (buf[i + 4] << 8) | buf[i + 5]
    return 6, 6 + n + 1


def parse_frame(frame: bytes) -> XbusFrame:
    """Split one whole Xbus frame; raises ``XsensFrameError`` when it is not exactly one valid
    frame (preamble, length, checksum)."""
    if len(frame) < 5 or frame[0] != PREAMBLE:
        raise XsensFrameError(f"not an Xbus frame: {len(frame)} bytes, starts {frame[:1].hex()}")
    extent = _frame_extent(frame, 0)
    if extent is None:
        raise XsensFrameError("truncated extended-length header")
    header, total = extent
    if total != len(frame):
        raise XsensFrameError(f"length field says {total} bytes, frame has {len(frame)}")
    if sum(frame[1:]) & 0xFF:
        raise XsensFrameError(f"checksum mismatch (sum 0x{sum(frame[1:]) & 0xFF:02x})")
    return XbusFrame(bid=frame[1], mid=frame[2], payload=bytes(frame[header:-1]))


class XbusFramer:
    """Splits an Xbus byte stream into whole frames, resynchronising after garbage.

    ``feed(data)`` returns the frames completed by ``data`` (bytes, preamble to checksum). A
    preamble whose length exceeds ``max_payload`` or whose checksum fails is dropped one byte at
    a time and the scan goes on from the next byte, so a frame hidden behind a false preamble is
    still found. With ``bid`` set (default 0xFF, what an MTi sends on its serial port), a
    preamble followed by another bus id is rejected too, which makes a false frame in garbage
    256 times rarer than the 8-bit checksum alone would. ``counters`` holds ``frames``,
    ``garbage_bytes``, and one count per rejected preamble byte: ``bad_bid``, ``oversize``,
    ``checksum``. Every byte fed is accounted for: after ``flush``, bytes fed = bytes in frames +
    ``garbage_bytes`` + ``bad_bid`` + ``oversize`` + ``checksum``.
    """

    def __init__(self, *, max_payload: int = MAX_PAYLOAD, bid: int | None = BID_MASTER) -> None:
        self.max_payload = max_payload
        self.bid = bid
        self.counters: Counter[str] = Counter()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        i = 0
        while True:
            j = buf.find(PREAMBLE, i)
            if j < 0:
                self.counters["garbage_bytes"] += len(buf) - i
                i = len(buf)
                break
            if j > i:
                self.counters["garbage_bytes"] += j - i
            i = j
            if self.bid is not None and len(buf) - i >= 2 and buf[i + 1] != self.bid:
                self.counters["bad_bid"] += 1
                i += 1
                continue
            extent = _frame_extent(buf, i)
            if extent is None:
                break
            header, total = extent
            if total - header - 1 > self.max_payload:
                self.counters["oversize"] += 1
                i += 1
                continue
            if len(buf) - i < total:
                break
            if sum(memoryview(buf)[i + 1 : i + total]) & 0xFF:
                self.counters["checksum"] += 1
                i += 1
                continue
            frames.append(bytes(buf[i : i + total]))
            self.counters["frames"] += 1
            i += total
        del buf[:i]
        return frames

    def flush(self) -> list[bytes]:
        """End of stream: the preamble of a frame the stream never completed is garbage; the
        scan goes on behind it, so a false length field at the end hides no frame. Returns the
        frames found that way and leaves the buffer empty."""
        frames: list[bytes] = []
        while self._buf:
            self.counters["garbage_bytes"] += 1
            del self._buf[:1]
            frames += self.feed(b"")
        return frames


# --------------------------------------------------------------------------- number formats


def encode_floats(values: Sequence[float], fmt: NumberFormat) -> bytes:
    """Big-endian encoding of ``values`` in one of the four MTData2 number formats; raises
    ``XsensError`` when a value does not fit a fixed-point format."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if fmt == NumberFormat.FLOAT32:
        return v.astype(">f4").tobytes()
    if fmt == NumberFormat.FLOAT64:
        return v.astype(">f8").tobytes()
    if not np.all(np.isfinite(v)):
        raise XsensError("fixed-point formats cannot carry NaN or infinity")
    if fmt == NumberFormat.FP1220:
        scaled = np.round(v * 2.0**20)
        if np.any(scaled < -(2**31)) or np.any(scaled > 2**31 - 1):
            raise XsensError(f"value out of the FP12.20 range: {values}")
        return scaled.astype(">i4").tobytes()
    if fmt == NumberFormat.FP1632:
        scaled = np.round(v * 2.0**32)
        if np.any(scaled < -(2.0**47)) or np.any(scaled > 2.0**47 - 1):
            raise XsensError(f"value out of the FP16.32 range: {values}")
        fixed = scaled.astype(np.int64)
        out = np.empty(v.size, dtype=_FP1632_DTYPE)
        out["frac"] = (fixed & 0xFFFFFFFF).astype(np.uint32)
        out["int"] = (fixed >> 32).astype(np.int16)
        return out.tobytes()
    raise XsensError(f"unknown number format {fmt!r}")


def decode_floats(data: bytes, fmt: NumberFormat) -> np.ndarray:
    """Inverse of ``encode_floats``: float64 array of the values in ``data`` (a NaN or infinity
    on the wire stays one)."""
    if fmt == NumberFormat.FLOAT32:
        with np.errstate(invalid="ignore"):
            return np.frombuffer(data, dtype=">f4").astype(np.float64)
    if fmt == NumberFormat.FLOAT64:
        return np.frombuffer(data, dtype=">f8").astype(np.float64)
    if fmt == NumberFormat.FP1220:
        return np.frombuffer(data, dtype=">i4").astype(np.float64) / 2.0**20
    if fmt == NumberFormat.FP1632:
        raw = np.frombuffer(data, dtype=_FP1632_DTYPE)
        fixed = (raw["int"].astype(np.int64) << 32) | raw["frac"].astype(np.int64)
        return fixed.astype(np.float64) / 2.0**32
    raise XsensError(f"unknown number format {fmt!r}")


# --------------------------------------------------------------------------- MTData2 encoding


def encode_mtdata2(items: Sequence[tuple[int, bytes]]) -> bytes:
    """MTData2 payload from ``(xdi, data)`` items (XDI uint16 BE, size uint8, data)."""
    out = bytearray()
    for xdi, data in items:
        if not 0 <= xdi <= 0xFFFF:
            raise XsensError(f"XDI 0x{xdi:x} does not fit 16 bits")
        if len(data) > 0xFF:
            raise XsensError(f"item 0x{xdi:04x} of {len(data)} bytes exceeds 255")
        out += struct.pack(">HB", xdi, len(data)) + data
    return bytes(out)


def mtdata2_frame(items: Sequence[tuple[int, bytes]], *, bid: int = BID_MASTER) -> bytes:
    """A whole MTData2 Xbus frame from ``(xdi, data)`` items."""
    return xbus_frame(MID_MTDATA2, encode_mtdata2(items), bid=bid)


def encode_float_item(
    xdi: int,
    values: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """``(xdi | frame | fmt, data)`` for a floating-point quantity."""
    group = xdi & 0xFFF0
    if group not in _FLOAT_ITEMS:
        raise XsensError(f"XDI 0x{xdi:04x} is not a floating-point quantity")
    n = _FLOAT_ITEMS[group][1]
    if len(values) != n:
        raise XsensError(f"XDI 0x{group:04x} takes {n} values, got {len(values)}")
    return group | int(frame) | int(fmt), encode_floats(values, fmt)


def encode_quaternion(
    q: Sequence[float], fmt: NumberFormat = NumberFormat.FLOAT32, frame: CoordFrame = CoordFrame.ENU
) -> tuple[int, bytes]:
    """Orientation quaternion (w, x, y, z), sensor to the earth frame ``frame``."""
    return encode_float_item(Xdi.QUATERNION, q, fmt, frame)


def encode_euler(
    rpy_deg: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Euler angles (roll, pitch, yaw) in degrees."""
    return encode_float_item(Xdi.EULER_ANGLES, rpy_deg, fmt, frame)


def encode_acceleration(
    acc: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Calibrated acceleration in the sensor frame, m/s^2 (gravity included)."""
    return encode_float_item(Xdi.ACCELERATION, acc, fmt, frame)


def encode_free_acceleration(
    acc: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Free acceleration (gravity removed) in the earth frame, m/s^2."""
    return encode_float_item(Xdi.FREE_ACCELERATION, acc, fmt, frame)


def encode_rate_of_turn(
    gyr: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Calibrated rate of turn in the sensor frame, rad/s."""
    return encode_float_item(Xdi.RATE_OF_TURN, gyr, fmt, frame)


def encode_delta_v(
    dv: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Strapdown-integrated velocity increment, m/s."""
    return encode_float_item(Xdi.DELTA_V, dv, fmt, frame)


def encode_delta_q(
    dq: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Strapdown-integrated orientation increment (w, x, y, z)."""
    return encode_float_item(Xdi.DELTA_Q, dq, fmt, frame)


def encode_magnetic_field(
    mag: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Magnetic field in the sensor frame, normalised units (a.u.)."""
    return encode_float_item(Xdi.MAGNETIC_FIELD, mag, fmt, frame)


def encode_velocity(
    vel: Sequence[float],
    fmt: NumberFormat = NumberFormat.FLOAT32,
    frame: CoordFrame = CoordFrame.ENU,
) -> tuple[int, bytes]:
    """Velocity in the earth frame, m/s."""
    return encode_float_item(Xdi.VELOCITY_XYZ, vel, fmt, frame)


def encode_lat_lon(
    lat_deg: float, lon_deg: float, fmt: NumberFormat = NumberFormat.FLOAT64
) -> tuple[int, bytes]:
    """WGS84 latitude and longitude, degrees."""
    return encode_float_item(Xdi.LAT_LON, (lat_deg, lon_deg), fmt)


def encode_altitude(h_m: float, fmt: NumberFormat = NumberFormat.FLOAT64) -> tuple[int, bytes]:
    """Height above the WGS84 ellipsoid, metres."""
    return encode_float_item(Xdi.ALTITUDE_ELLIPSOID, (h_m,), fmt)


def encode_temperature(t_c: float, fmt: NumberFormat = NumberFormat.FLOAT32) -> tuple[int, bytes]:
    """Internal temperature, degrees Celsius."""
    return encode_float_item(Xdi.TEMPERATURE, (t_c,), fmt)


def encode_packet_counter(counter: int) -> tuple[int, bytes]:
    """PacketCounter (uint16, wraps at 65536)."""
    return Xdi.PACKET_COUNTER, struct.pack(">H", counter & 0xFFFF)


def encode_sample_time_fine(ticks: int) -> tuple[int, bytes]:
    """SampleTimeFine: uint32 ticks of 10 kHz (wraps at 2**32)."""
    return Xdi.SAMPLE_TIME_FINE, struct.pack(">I", ticks & 0xFFFFFFFF)


def encode_status_word(word: int) -> tuple[int, bytes]:
    """StatusWord (uint32)."""
    return Xdi.STATUS_WORD, struct.pack(">I", word & 0xFFFFFFFF)


def encode_status_byte(status: int) -> tuple[int, bytes]:
    """StatusByte (uint8)."""
    return Xdi.STATUS_BYTE, struct.pack(">B", status & 0xFF)


def encode_baro_pressure(pressure_pa: int) -> tuple[int, bytes]:
    """BaroPressure, Pa (uint32)."""
    return Xdi.BARO_PRESSURE, struct.pack(">I", int(pressure_pa) & 0xFFFFFFFF)


def encode_utc_time(
    t_ns: int, flags: int = UTC_FLAG_VALID_TOW | UTC_FLAG_VALID_WNO | UTC_FLAG_VALID_UTC
) -> tuple[int, bytes]:
    """UtcTime from int64 ns since the Unix epoch (UTC): ns-of-second (uint32), year (uint16),
    month, day, hour, minute, second, flags (uint8 each)."""
    seconds, ns = divmod(int(t_ns), 1_000_000_000)
    t = dt.datetime.fromtimestamp(seconds, tz=dt.UTC)
    data = _UTC_STRUCT.pack(ns, t.year, t.month, t.day, t.hour, t.minute, t.second, flags & 0xFF)
    return Xdi.UTC_TIME, data


# --------------------------------------------------------------------------- MTData2 decoding


@dataclass(frozen=True, slots=True)
class MtData2:
    """One decoded MTData2 message; a field is None where the message did not carry it.

    Units and frames as in the module docstring. ``frames`` and ``formats`` give, for each
    floating-point field present, the earth frame and number format its XDI declared.
    ``unknown_xdis`` lists the XDIs skipped as unknown; ``skipped`` counts skipped items by
    reason.
    """

    packet_counter: int | None = None
    sample_time_fine: int | None = None
    sample_time_coarse: int | None = None
    utc_ns: int | None = None
    utc_valid: bool | None = None
    temperature_c: float | None = None
    quaternion: Quat | None = None
    rotation_matrix: tuple[Vec3, Vec3, Vec3] | None = None
    euler_deg: Vec3 | None = None
    acceleration: Vec3 | None = None
    free_acceleration: Vec3 | None = None
    acceleration_hr: Vec3 | None = None
    delta_v: Vec3 | None = None
    rate_of_turn: Vec3 | None = None
    rate_of_turn_hr: Vec3 | None = None
    delta_q: Quat | None = None
    magnetic_field: Vec3 | None = None
    lat_lon_deg: tuple[float, float] | None = None
    altitude_m: float | None = None
    position_ecef_m: Vec3 | None = None
    velocity: Vec3 | None = None
    status_byte: int | None = None
    status_word: int | None = None
    pressure_pa: int | None = None
    frames: dict[str, CoordFrame] = field(default_factory=dict)
    formats: dict[str, NumberFormat] = field(default_factory=dict)
    unknown_xdis: tuple[int, ...] = ()
    skipped: dict[str, int] = field(default_factory=dict)


def _decode_utc(data: bytes) -> tuple[int, bool] | None:
    ns, year, month, day, hour, minute, second, flags = _UTC_STRUCT.unpack(data)
    if ns >= 1_000_000_000:
        return None
    try:
        t = dt.datetime(year, month, day, hour, minute, min(second, 59), tzinfo=dt.UTC)
    except ValueError:
        return None
    # A leap second (second == 60) is folded onto :59 plus one second.
    seconds = calendar.timegm(t.timetuple()) + (second - 59 if second > 59 else 0)
    return seconds * 1_000_000_000 + ns, bool(flags & UTC_FLAG_VALID_UTC)


def decode_mtdata2(payload: bytes) -> MtData2:
    """Decode an MTData2 payload; never raises (see the module's error policy)."""
    values: dict[str, object] = {}
    frames: dict[str, CoordFrame] = {}
    formats: dict[str, NumberFormat] = {}
    unknown: list[int] = []
    skipped: Counter[str] = Counter()
    i, n = 0, len(payload)
    while i < n:
        if n - i < 3:
            skipped["truncated"] += 1
            break
        xdi = (payload[i] << 8) | payload[i + 1]
        size = payload[i + 2]
        data = payload[i + 3 : i + 3 + size]
        i += 3 + size
        if len(data) < size:
            skipped["truncated"] += 1
            break
        group = xdi & 0xFFF0
        if group in _FLOAT_ITEMS:
            name, count = _FLOAT_ITEMS[group]
            fmt = NumberFormat(xdi & 0x3)
            frame_bits = xdi & 0xC
            if frame_bits == 0xC or size != count * _FORMAT_SIZE[fmt]:
                skipped["bad_size" if frame_bits != 0xC else "unknown_xdi"] += 1
                if frame_bits == 0xC:
                    unknown.append(xdi)
                continue
            vals = tuple(float(x) for x in decode_floats(data, fmt))
            if name in _SCALAR_FLOATS:
                values[name] = vals[0]
            elif name == "rotation_matrix":
                # Sent column by column (a b c d e f g h i = columns [a b c], [d e f], [g h i]).
                values[name] = tuple(tuple(vals[r + 3 * c] for c in range(3)) for r in range(3))
            else:
                values[name] = vals
            frames[name] = CoordFrame(frame_bits)
            formats[name] = fmt
        elif xdi in _INT_ITEMS:
            name, fmt_str = _INT_ITEMS[xdi]
            if size != struct.calcsize(fmt_str):
                skipped["bad_size"] += 1
                continue
            values[name] = struct.unpack(fmt_str, data)[0]
        elif xdi == Xdi.UTC_TIME:
            if size != _UTC_STRUCT.size:
                skipped["bad_size"] += 1
                continue
            utc = _decode_utc(data)
            if utc is None:
                skipped["bad_utc"] += 1
                continue
            values["utc_ns"], values["utc_valid"] = utc
        else:
            unknown.append(xdi)
            skipped["unknown_xdi"] += 1
    return MtData2(
        **values,  # type: ignore[arg-type]
        frames=frames,
        formats=formats,
        unknown_xdis=tuple(unknown),
        skipped=dict(skipped),
    )


# --------------------------------------------------------------------------- messages and IMU table


def xbus_message(frame: bytes, host_ns: int) -> XbusMessage:
    """``XbusMessage`` for one frame read at ``host_ns``; ``sensor_ns`` is the frame's UtcTime
    where it carries a valid one, else ``host_ns``. Usable as a ``SerialSource`` message
    factory."""
    sensor_ns = host_ns
    try:
        parsed = parse_frame(frame)
    except XsensFrameError:
        parsed = None
    if parsed is not None and parsed.mid == MID_MTDATA2:
        data = decode_mtdata2(parsed.payload)
        if data.utc_ns is not None and data.utc_valid:
            sensor_ns = data.utc_ns
    return XbusMessage(host_ns=host_ns, sensor_ns=sensor_ns, frame=bytes(frame))


IMU_CSV_COLUMNS = (
    "t_ns", "qw", "qx", "qy", "qz", "ax", "ay", "az", "gx", "gy", "gz",
    "packet_counter", "sample_time_fine",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class ImuRow:
    """One IMU sample for imu.csv: ``t_ns`` = the message's sensor stamp (int64 ns UTC);
    quaternion (w, x, y, z) as the device output it; acceleration m/s^2 and rate of turn rad/s
    in the sensor frame; None where the message did not carry the field."""

    t_ns: int
    quaternion: Quat | None
    acceleration: Vec3 | None
    rate_of_turn: Vec3 | None
    packet_counter: int | None
    sample_time_fine: int | None

    def csv_fields(self) -> list[str]:
        """The row in ``IMU_CSV_COLUMNS`` order, empty strings where absent."""

        def cells(v: Sequence[float] | None, n: int) -> list[str]:
            return [repr(x) for x in v] if v is not None else [""] * n

        return [
            str(self.t_ns),
            *cells(self.quaternion, 4),
            *cells(self.acceleration, 3),
            *cells(self.rate_of_turn, 3),
            "" if self.packet_counter is None else str(self.packet_counter),
            "" if self.sample_time_fine is None else str(self.sample_time_fine),
        ]


class ImuDecoder:
    """Turns ``XbusMessage``s into ``ImuRow``s; counts what it skips in ``counters``
    (``bad_frame``, ``other_mid``, ``no_imu_data``, and the MTData2 item reasons)."""

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()

    def row(self, msg: XbusMessage) -> ImuRow | None:
        try:
            frame = parse_frame(msg.frame)
        except XsensFrameError:
            self.counters["bad_frame"] += 1
            return None
        if frame.mid != MID_MTDATA2:
            self.counters["other_mid"] += 1
            return None
        data = decode_mtdata2(frame.payload)
        self.counters.update(data.skipped)
        if (
            data.quaternion is None
            and data.acceleration is None
            and data.rate_of_turn is None
            and data.packet_counter is None
            and data.sample_time_fine is None
        ):
            self.counters["no_imu_data"] += 1
            return None
        self.counters["rows"] += 1
        return ImuRow(
            t_ns=msg.sensor_ns,
            quaternion=data.quaternion,
            acceleration=data.acceleration,
            rate_of_turn=data.rate_of_turn,
            packet_counter=data.packet_counter,
            sample_time_fine=data.sample_time_fine,
        )


def imu_rows(
    messages: Iterable[XbusMessage], decoder: ImuDecoder | None = None
) -> Iterator[ImuRow]:
    """The IMU rows of ``messages`` in their order; pass a ``decoder`` to read its counters."""
    decoder = decoder if decoder is not None else ImuDecoder()
    for msg in messages:
        row = decoder.row(msg)
        if row is not None:
            yield row


def write_imu_csv(rows: Iterable[ImuRow], path: str | Path) -> int:
    """Write imu.csv (``IMU_CSV_COLUMNS``); returns the number of rows written."""
    count = 0
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(IMU_CSV_COLUMNS)
        for row in rows:
            writer.writerow(row.csv_fields())
            count += 1
    return count


def read_xbus_stream(data: bytes, framer: XbusFramer | None = None) -> Iterator[bytes]:
    """Whole frames in a raw Xbus byte stream (e.g. a file); pass a ``framer`` to read its
    counters."""
    framer = framer if framer is not None else XbusFramer()
    yield from framer.feed(data)
    yield from framer.flush()


def _signed_ticks(delta: int) -> int:
    """A SampleTimeFine difference (mod 2**32) as the nearest signed value."""
    return ((delta + 2**31) % 2**32) - 2**31


def read_xbus_log(
    data: bytes | str | Path, *, start_ns: int | None = None, framer: XbusFramer | None = None
) -> list[XbusMessage]:
    """The frames of a raw Xbus byte stream (bytes, or a path) as ``XbusMessage``s.

    A raw log has no receive stamps, so ``host_ns = sensor_ns`` = the frame's valid UtcTime;
    a frame without one is placed from its SampleTimeFine (10 kHz) relative to the last frame
    that had both (the first such frame for those before it), or relative to ``start_ns`` (the
    first SampleTimeFine of the log is taken to be at ``start_ns``) where the log has no
    UtcTime at all; a frame with neither gets the time of the frame before it. Raises
    ``XsensTimeError`` when nothing can be placed. Pass a ``framer`` to read its counters.
    """
    raw = data if isinstance(data, bytes) else Path(data).read_bytes()
    frames = list(read_xbus_stream(raw, framer))
    decoded: list[MtData2 | None] = []
    for frame in frames:
        parsed = parse_frame(frame)  # the framer only yields valid frames
        decoded.append(decode_mtdata2(parsed.payload) if parsed.mid == MID_MTDATA2 else None)
    anchor: tuple[int, int] | None = None  # (utc_ns, sample_time_fine)
    for d in decoded:
        if (
            d is not None
            and d.utc_valid
            and d.utc_ns is not None
            and d.sample_time_fine is not None
        ):
            anchor = (d.utc_ns, d.sample_time_fine)
            break
    if anchor is None and start_ns is not None:
        first_stf = next((d.sample_time_fine for d in decoded if d and d.sample_time_fine), None)
        anchor = None if first_stf is None else (start_ns, first_stf)
    stamps: list[int | None] = []
    for d in decoded:
        t: int | None = None
        if d is not None and d.utc_valid and d.utc_ns is not None:
            t = d.utc_ns
            if d.sample_time_fine is not None:
                anchor = (d.utc_ns, d.sample_time_fine)
        elif d is not None and d.sample_time_fine is not None and anchor is not None:
            ticks = _signed_ticks(d.sample_time_fine - anchor[1])
            t = anchor[0] + ticks * (1_000_000_000 // SAMPLE_TIME_FINE_HZ)
        stamps.append(t)
    known = [t for t in stamps if t is not None]
    if frames and not known:
        raise XsensTimeError(
            "the Xbus log has no UtcTime and no SampleTimeFine to place it: give start_ns"
        )
    out: list[XbusMessage] = []
    last = known[0] if known else 0
    for frame, t in zip(frames, stamps, strict=True):
        last = t if t is not None else last
        out.append(XbusMessage(host_ns=last, sensor_ns=last, frame=frame))
    return out
