"""MTData2 encoding: number formats, items and whole MTData2 frames.

``encode_floats`` writes values in one of the four number formats (Float32, FP12.20, FP16.32,
Float64; big-endian), ``encode_mtdata2`` / ``mtdata2_frame`` build a payload / frame from
``(xdi, data)`` items, and one ``encode_*`` helper per quantity builds its item. Units as the
device outputs them (see ``drivers.xsens``). The encoders raise ``XsensError`` for a value or an
item that does not fit.
"""

from __future__ import annotations

import datetime as dt
import struct
from collections.abc import Sequence

import numpy as np

from drivers.xsens.errors import XsensError
from drivers.xsens.framing import xbus_frame
from drivers.xsens.xdi import (
    _FLOAT_ITEMS,
    _FP1632_DTYPE,
    _UTC_STRUCT,
    BID_MASTER,
    MID_MTDATA2,
    UTC_FLAG_VALID_TOW,
    UTC_FLAG_VALID_UTC,
    UTC_FLAG_VALID_WNO,
    CoordFrame,
    NumberFormat,
    Xdi,
)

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
