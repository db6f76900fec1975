"""MTData2 decoding: number formats and ``decode_mtdata2`` to an ``MtData2`` record.

``decode_floats`` is the inverse of ``encode_floats``. ``decode_mtdata2`` never raises: it
decodes every well-formed item, and counts what it skips in ``MtData2.skipped`` by reason
(``unknown_xdi``, ``bad_size``, ``truncated``, ``bad_utc``).
"""

from __future__ import annotations

import calendar
import datetime as dt
import struct
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from drivers.xsens.errors import XsensError
from drivers.xsens.xdi import (
    _FLOAT_ITEMS,
    _FORMAT_SIZE,
    _FP1632_DTYPE,
    _INT_ITEMS,
    _SCALAR_FLOATS,
    _UTC_STRUCT,
    UTC_FLAG_VALID_UTC,
    CoordFrame,
    NumberFormat,
    Quat,
    Vec3,
    Xdi,
)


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


_FORMATS = tuple(NumberFormat(k) for k in range(4))  # by XDI bits 0-1 (an enum call is slow)
_FRAMES = {f.value: f for f in CoordFrame}


@lru_cache(maxsize=64)
def _float_struct(fmt: NumberFormat, count: int) -> struct.Struct:
    code = {NumberFormat.FLOAT32: "f", NumberFormat.FLOAT64: "d", NumberFormat.FP1220: "i"}[fmt]
    return struct.Struct(f">{count}{code}")


def _unpack_floats(data: bytes, fmt: NumberFormat, count: int) -> tuple[float, ...]:
    """``decode_floats`` as a tuple of Python floats, with struct for the 4- and 8-byte
    formats (an item has 1-9 values: numpy's per-call overhead would dominate)."""
    if fmt == NumberFormat.FP1632:
        return tuple(float(x) for x in decode_floats(data, fmt))
    vals = _float_struct(fmt, count).unpack(data)
    if fmt == NumberFormat.FP1220:
        return tuple(v / 2.0**20 for v in vals)
    return vals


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
    seconds = _utc_seconds(year, month, day, hour, minute, second)
    if seconds is None:
        return None
    return seconds * 1_000_000_000 + ns, bool(flags & UTC_FLAG_VALID_UTC)


@lru_cache(maxsize=16)  # one date-time per second, at an IMU's 100-400 Hz
def _utc_seconds(year: int, month: int, day: int, hour: int, minute: int, second: int
                 ) -> int | None:
    """Seconds since the Unix epoch; None for an impossible date or time."""
    try:
        t = dt.datetime(year, month, day, hour, minute, min(second, 59), tzinfo=dt.UTC)
    except ValueError:
        return None
    # A leap second (second == 60) is folded onto :59 plus one second.
    return calendar.timegm(t.timetuple()) + (second - 59 if second > 59 else 0)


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
            fmt = _FORMATS[xdi & 0x3]
            frame_bits = xdi & 0xC
            if frame_bits == 0xC or size != count * _FORMAT_SIZE[fmt]:
                skipped["bad_size" if frame_bits != 0xC else "unknown_xdi"] += 1
                if frame_bits == 0xC:
                    unknown.append(xdi)
                continue
            vals = _unpack_floats(data, fmt, count)
            if name in _SCALAR_FLOATS:
                values[name] = vals[0]
            elif name == "rotation_matrix":
                # Sent column by column (a b c d e f g h i = columns [a b c], [d e f], [g h i]).
                values[name] = tuple(tuple(vals[r + 3 * c] for c in range(3)) for r in range(3))
            else:
                values[name] = vals
            frames[name] = _FRAMES[frame_bits]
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
