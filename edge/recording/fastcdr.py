"""Direct CDR encoding and decoding of edge's own fixed-layout messages.

mcap_ros2's dynamic decoder walks the message definition field by field for every message
(about 80 us per Velodyne packet), and its encoder the same way (about 10-14 us a message, a
third of the Recorder's cost per message); our raw streams have four fixed layouts, written and
read here with a few ``struct`` calls. Decoding gives the same raw message, value for value, as
the dynamic decoder followed by :func:`edge.recording.layout.from_ros` (including what fails: a
string that is not UTF-8, a sentence that is not Latin-1, a message cut short in a fixed field);
encoding gives the dynamic encoder's bytes for the ROS message dicts of
:func:`edge.recording.layout.to_ros`, byte for byte, and the same ``struct.error`` for a value out
of its field's range. The camera topics (CompressedImage, CameraInfo, 10 messages a second) keep
the dynamic encoder.

Decoding is used only where the channel's schema is one of ours, byte for byte
(``schemas.DEFINITIONS``), with the ``cdr`` message encoding; a big-endian message (never written
by edge) and every other schema go through the dynamic decoder.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from drivers.messages import LidarPacket, NmeaSentence, RawMessage, XbusMessage
from edge.recording import schemas as s

_NS = 1_000_000_000
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_VELODYNE_DATA = 1206
#: the CDR encapsulation header of little-endian plain CDR
_CDR_LE = b"\x00\x01\x00\x00"
_STAMP_PORT = struct.Struct("<iIHxx")  # stamp, uint16 port, padding to the sequence length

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


# -- encoding ------------------------------------------------------------------------------------

#: a ROS message as layout.to_ros gives it -> its CDR bytes
FastEncoder = Callable[[dict[str, Any]], bytes]


def _pad4(n: int) -> bytes:
    """Zero padding from CDR offset ``n`` (counted after the header) to the next multiple of 4."""
    return bytes(-n % 4)


def _header_bytes(header: dict[str, Any]) -> bytes:
    """std_msgs/Header (stamp, frame_id) at the start of the message, after the CDR header."""
    st, frame_id = header["stamp"], header["frame_id"].encode("utf-8")
    return _STAMP.pack(st["sec"], st["nanosec"]) + _U32.pack(len(frame_id) + 1) + frame_id + b"\0"


def encode_velodyne_packet(ros: dict[str, Any]) -> bytes:
    data = bytes(ros["data"])
    if len(data) != _VELODYNE_DATA:
        raise ValueError(f"a VelodynePacket holds {_VELODYNE_DATA} bytes, not {len(data)}")
    st = ros["stamp"]
    return _CDR_LE + _STAMP.pack(st["sec"], st["nanosec"]) + data


def encode_udp_packet(ros: dict[str, Any]) -> bytes:
    st, data = ros["stamp"], bytes(ros["data"])
    return b"".join((_CDR_LE, _STAMP_PORT.pack(st["sec"], st["nanosec"], ros["port"]),
                     _U32.pack(len(data)), data))


def encode_nmea_sentence(ros: dict[str, Any]) -> bytes:
    head = _header_bytes(ros["header"])
    text = ros["sentence"].encode("utf-8")
    return b"".join((_CDR_LE, head, _pad4(len(head)), _U32.pack(len(text) + 1), text, b"\0"))


def encode_xbus_frame(ros: dict[str, Any]) -> bytes:
    head = _header_bytes(ros["header"])
    data = bytes(ros["data"])
    return b"".join((_CDR_LE, head, _pad4(len(head)), _U32.pack(len(data)), data))


ENCODERS: dict[str, FastEncoder] = {
    s.VELODYNE_PACKET: encode_velodyne_packet,
    s.UDP_PACKET: encode_udp_packet,
    s.NMEA_SENTENCE: encode_nmea_sentence,
    s.XBUS_FRAME: encode_xbus_frame,
}
