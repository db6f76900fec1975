"""Velodyne position (telemetry) packets: the 512-byte UDP payloads on port 8308.

Layout per the VLP-16 user manual: bytes 198..201 the timestamp (uint32 LE, microseconds past the
top of the hour), byte 202 the PPS status, from byte 206 the NMEA sentence ($GPRMC, or $GPGGA on
some firmware) as received from the GNSS receiver, NUL-padded.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from drivers.velodyne.calibration import POSITION_PACKET_SIZE
from drivers.velodyne.encoder import (
    HOUR_US,
    POSITION_NMEA_MAX,
    POSITION_NMEA_OFFSET,
    POSITION_PPS_OFFSET,
    POSITION_TIMESTAMP_OFFSET,
)
from drivers.velodyne.errors import PacketError


class PpsStatus(enum.IntEnum):
    """The sensor's PPS lock state, byte 202 of a position packet."""

    ABSENT = 0
    SYNCHRONISING = 1
    LOCKED = 2
    ERROR = 3


@dataclass(frozen=True, slots=True)
class PositionPacket:
    """One decoded position packet.

    ``timestamp_us``: microseconds past the top of the hour (the sensor clock); ``pps_status``:
    ``PpsStatus``; ``nmea``: the NMEA sentence bytes from ``$`` up to and excluding CR LF, or
    ``b""`` where the sensor has no GNSS receiver attached.
    """

    timestamp_us: int
    pps_status: PpsStatus
    nmea: bytes


def parse_position_packet(data: bytes) -> PositionPacket:
    """Parse a 512-byte position packet; raises ``PacketError`` (a ``VelodyneError``) for a wrong
    length, a timestamp beyond one hour, an unknown PPS status, or NMEA bytes that are not a
    printable ASCII sentence starting with ``$``."""
    if len(data) != POSITION_PACKET_SIZE:
        raise PacketError(f"position packet must be {POSITION_PACKET_SIZE} bytes, got {len(data)}")
    timestamp_us = int.from_bytes(
        data[POSITION_TIMESTAMP_OFFSET : POSITION_TIMESTAMP_OFFSET + 4], "little"
    )
    if timestamp_us >= HOUR_US:
        raise PacketError(f"position packet timestamp {timestamp_us} us exceeds one hour")
    try:
        pps = PpsStatus(data[POSITION_PPS_OFFSET])
    except ValueError:
        raise PacketError(f"unknown PPS status {data[POSITION_PPS_OFFSET]}") from None
    field = bytes(data[POSITION_NMEA_OFFSET : POSITION_NMEA_OFFSET + POSITION_NMEA_MAX])
    nmea = field.split(b"\0", 1)[0].rstrip(b"\r\n")
    if nmea and (not nmea.startswith(b"$") or not all(0x20 <= c < 0x7F for c in nmea)):
        raise PacketError(f"position packet NMEA field is not a sentence: {nmea[:40]!r}")
    return PositionPacket(timestamp_us=timestamp_us, pps_status=pps, nmea=nmea)
