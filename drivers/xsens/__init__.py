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

Modules: ``xdi`` (MIDs, XDIs, number formats, coordinate frames, item tables), ``framing``
(``xbus_frame``, ``parse_frame``, ``XbusFramer``, ``read_xbus_stream``), ``encode``
(``encode_floats``, ``encode_mtdata2``, ``mtdata2_frame``, the ``encode_*`` item helpers),
``decode`` (``decode_floats``, ``MtData2``, ``decode_mtdata2``), ``messages`` (``xbus_message``,
``read_xbus_log``), ``imu_csv`` (``ImuRow``, ``ImuDecoder``, ``imu_rows``, ``write_imu_csv``),
``errors``. Everything public is re-exported here: import it from ``drivers.xsens``.

Streams: ``XbusFramer`` splits bytes into frames, ``xbus_message`` is the ``make_message`` of a
live ``SerialSource``, ``read_xbus_log`` places the frames of a raw log in time, and
``imu_rows`` / ``write_imu_csv`` make imu.csv.

Error policy: ``parse_frame`` raises ``XsensFrameError`` for anything that is not one whole valid
frame. ``decode_mtdata2`` never raises: it decodes every well-formed item, and counts what it
skips in ``MtData2.skipped`` by reason (``unknown_xdi``, ``bad_size``, ``truncated``,
``bad_utc``). ``XbusFramer`` never raises and counts what it skips in ``counters``.
"""

from __future__ import annotations

from drivers.xsens.decode import MtData2, decode_floats, decode_mtdata2
from drivers.xsens.encode import (
    encode_acceleration,
    encode_altitude,
    encode_baro_pressure,
    encode_delta_q,
    encode_delta_v,
    encode_euler,
    encode_float_item,
    encode_floats,
    encode_free_acceleration,
    encode_lat_lon,
    encode_magnetic_field,
    encode_mtdata2,
    encode_packet_counter,
    encode_quaternion,
    encode_rate_of_turn,
    encode_sample_time_fine,
    encode_status_byte,
    encode_status_word,
    encode_temperature,
    encode_utc_time,
    encode_velocity,
    mtdata2_frame,
)
from drivers.xsens.errors import XsensError, XsensFrameError, XsensTimeError
from drivers.xsens.framing import (
    XbusFrame,
    XbusFramer,
    parse_frame,
    read_xbus_stream,
    xbus_checksum,
    xbus_frame,
)
from drivers.xsens.imu_csv import IMU_CSV_COLUMNS, ImuDecoder, ImuRow, imu_rows, write_imu_csv
from drivers.xsens.messages import read_xbus_log, xbus_message
from drivers.xsens.xdi import (
    BID_MASTER,
    EXTENDED_LENGTH,
    MAX_PAYLOAD,
    MID_MTDATA2,
    PREAMBLE,
    SAMPLE_TIME_FINE_HZ,
    UTC_FLAG_VALID_TOW,
    UTC_FLAG_VALID_UTC,
    UTC_FLAG_VALID_WNO,
    CoordFrame,
    NumberFormat,
    Quat,
    Vec3,
    Xdi,
)

__all__ = [
    "BID_MASTER",
    "EXTENDED_LENGTH",
    "IMU_CSV_COLUMNS",
    "MAX_PAYLOAD",
    "MID_MTDATA2",
    "PREAMBLE",
    "SAMPLE_TIME_FINE_HZ",
    "UTC_FLAG_VALID_TOW",
    "UTC_FLAG_VALID_UTC",
    "UTC_FLAG_VALID_WNO",
    "CoordFrame",
    "ImuDecoder",
    "ImuRow",
    "MtData2",
    "NumberFormat",
    "Quat",
    "Vec3",
    "XbusFrame",
    "XbusFramer",
    "Xdi",
    "XsensError",
    "XsensFrameError",
    "XsensTimeError",
    "decode_floats",
    "decode_mtdata2",
    "encode_acceleration",
    "encode_altitude",
    "encode_baro_pressure",
    "encode_delta_q",
    "encode_delta_v",
    "encode_euler",
    "encode_float_item",
    "encode_floats",
    "encode_free_acceleration",
    "encode_lat_lon",
    "encode_magnetic_field",
    "encode_mtdata2",
    "encode_packet_counter",
    "encode_quaternion",
    "encode_rate_of_turn",
    "encode_sample_time_fine",
    "encode_status_byte",
    "encode_status_word",
    "encode_temperature",
    "encode_utc_time",
    "encode_velocity",
    "imu_rows",
    "mtdata2_frame",
    "parse_frame",
    "read_xbus_log",
    "read_xbus_stream",
    "write_imu_csv",
    "xbus_checksum",
    "xbus_frame",
    "xbus_message",
]
