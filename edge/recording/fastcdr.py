"""Direct CDR decoding of edge's own fixed-layout messages into raw messages.

mcap_ros2's dynamic decoder walks the message definition field by field for every message
(about 80 us per Velodyne packet); our raw streams have four fixed layouts, read here with a few
``struct.unpack_from`` calls. The result is the same raw message, value for value, as the
dynamic decoder followed by :func:`edge.recording.layout.from_ros` (including what fails: a
string that is not UTF-8, a sentence that is not Latin-1, a message cut short in a fixed field).

Used only where the channel's schema is one of ours, byte for byte (``schemas.DEFINITIONS``),
with the ``cdr`` message encoding; a big-endian message (never written by edge) and every other
schema go through the dynamic decoder.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from drivers.messages import LidarPacket, NmeaSentence, RawMessage, XbusMessage
from edge.recording import schemas as s

_NS = 1_000_000_000
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_VELODYNE_DATA = 1206

#: (payload bytes, log time ns) -> raw messages; None: not little-endian CDR (use the dynamic
#: decoder)
FastDecoder = Callable[[bytes, int], list[RawMessage] | None]


def _align4(off: int) -> int:
    """The next 4-byte aligned offset (CDR alignment counts from after the 4-byte header)."""
    return off + (-(off - 4) % 4)


def _string(data: bytes, off: int) -> tuple[str, int]:
    """A CDR string at ``off`` (aligned here): (value, offset after it); as mcap_ros2 reads it."""
    off = _align4(off)
    (n,) = _U32.unpack_from(data, off)
    off += 4
    if n <= 1:
        return "", off + n
    return data[off : off + n - 1].decode("utf-8"), off + n


def _header_end(data: bytes) -> tuple[int, int]:
    """std_msgs/Header at the start: (stamp ns, offset after frame_id)."""
    sec, nsec = _STAMP.unpack_from(data, 4)
    _, off = _string(data, 12)
    return sec * _NS + nsec, off


def _little_endian(data: bytes) -> bool:
    if len(data) < 4:
        raise ValueError(f"CDR data of {len(data)} bytes: shorter than its 4-byte header")
    return data[1] & 1 == 1


def velodyne_packet(data: bytes, log_time: int) -> list[RawMessage] | None:
    if not _little_endian(data):
        return None
    sec, nsec = _STAMP.unpack_from(data, 4)
    return [LidarPacket(log_time, sec * _NS + nsec, data[12 : 12 + _VELODYNE_DATA])]


def udp_packet(data: bytes, log_time: int) -> list[RawMessage] | None:
    if not _little_endian(data):
        return None
    sec, nsec = _STAMP.unpack_from(data, 4)
    (port,) = _U16.unpack_from(data, 12)
    (n,) = _U32.unpack_from(data, 16)
    return [LidarPacket(log_time, sec * _NS + nsec, data[20 : 20 + n], port)]


def nmea_sentence(data: bytes, log_time: int) -> list[RawMessage] | None:
    if not _little_endian(data):
        return None
    t, off = _header_end(data)
    sentence, _ = _string(data, off)
    return [NmeaSentence(log_time, t, sentence.encode("latin-1"))]


def xbus_frame(data: bytes, log_time: int) -> list[RawMessage] | None:
    if not _little_endian(data):
        return None
    t, off = _header_end(data)
    off = _align4(off)
    (n,) = _U32.unpack_from(data, off)
    return [XbusMessage(log_time, t, data[off + 4 : off + 4 + n])]


DECODERS: dict[str, FastDecoder] = {
    s.VELODYNE_PACKET: velodyne_packet,
    s.UDP_PACKET: udp_packet,
    s.NMEA_SENTENCE: nmea_sentence,
    s.XBUS_FRAME: xbus_frame,
}


def decoder_for(schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> FastDecoder | None:
    """The direct decoder of a channel whose schema is exactly edge's own; None otherwise."""
    fast = DECODERS.get(schema_name)
    if fast is None or message_encoding != "cdr" or schema_encoding != "ros2msg":
        return None
    if bytes(schema_data) != s.DEFINITIONS[schema_name].encode("utf-8"):
        return None
    return fast
