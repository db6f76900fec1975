"""Xbus and MTData2 constants: message ids, data identifiers (XDIs), number formats, frames.

Wire format (Xsens MT Low-Level Communication Protocol):

- Xbus frame: ``PRE(0xFA) BID MID LEN [EXTLEN_HI EXTLEN_LO] DATA CS``. ``LEN == 0xFF`` means the
  payload length is the big-endian uint16 that follows.
- MTData2 (MID 0x36) payload: a sequence of items ``XDI (uint16 BE) SIZE (uint8) DATA``. For the
  floating-point quantities the XDI's low nibble selects the number format (bits 0-1: 0 Float32,
  1 FP12.20, 2 FP16.32, 3 Float64) and the coordinate frame (bits 2-3: 0x0 ENU, 0x4 NED,
  0x8 NWU). Everything is big-endian. FP12.20 is an int32 scaled by 2**-20; FP16.32 is 48 bits
  sent as the 32-bit fraction (uint32) followed by the 16-bit integer part (int16).

The item tables here (XDI group to ``MtData2`` field, component count, struct format, size per
number format) are shared by the encoders and the decoder.
"""

from __future__ import annotations

import struct
from enum import IntEnum

import numpy as np

PREAMBLE = 0xFA
BID_MASTER = 0xFF
MID_MTDATA2 = 0x36
EXTENDED_LENGTH = 0xFF
MAX_PAYLOAD = 2048
SAMPLE_TIME_FINE_HZ = 10_000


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
