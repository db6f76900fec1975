"""Write Velodyne packets: the format's inverse, for the simulator and the tests.

Layouts follow the VLP-16 user manual: a data packet is 12 blocks of 100 bytes (flag FF EE, azimuth
uint16 LE in hundredths of a degree, 32 channel records of uint16 LE distance in raw units and
uint8 reflectivity), a uint32 LE timestamp in microseconds past the top of the hour, the return
mode byte and the product id byte. A position packet is 512 bytes with the timestamp at byte 198,
the PPS status at byte 202 and the NMEA sentence from byte 206.
"""

from __future__ import annotations

import numpy as np

from drivers.velodyne.calibration import (
    BLOCK_FLAG,
    BLOCKS_PER_PACKET,
    CHANNELS_PER_BLOCK,
    PACKET_SIZE,
    POSITION_PACKET_SIZE,
    PRODUCT_VLP16,
    RETURN_STRONGEST,
)
from drivers.velodyne.errors import EncodeError

HOUR_NS = 3_600_000_000_000
HOUR_US = 3_600_000_000
POSITION_TIMESTAMP_OFFSET = 198
POSITION_PPS_OFFSET = 202
POSITION_NMEA_OFFSET = 206
POSITION_NMEA_MAX = 128
"""Bytes reserved for the NMEA sentence (206..333), as newer firmware and velodyne_decoder use."""

CHANNEL_DTYPE = np.dtype([("distance", "<u2"), ("reflectivity", "u1")])
BLOCK_DTYPE = np.dtype(
    [("flag", "<u2"), ("azimuth", "<u2"), ("channels", CHANNEL_DTYPE, (CHANNELS_PER_BLOCK,))]
)
PACKET_DTYPE = np.dtype(
    [
        ("blocks", BLOCK_DTYPE, (BLOCKS_PER_PACKET,)),
        ("timestamp", "<u4"),
        ("return_mode", "u1"),
        ("product_id", "u1"),
    ]
)
assert PACKET_DTYPE.itemsize == PACKET_SIZE


def _checked(name: str, array: np.ndarray, shape: tuple[int, ...], limit: int) -> np.ndarray:
    array = np.asarray(array)
    if array.shape != shape:
        raise EncodeError(f"{name} must have shape {shape}, got {array.shape}")
    if array.size and (array.min() < 0 or array.max() > limit):
        raise EncodeError(f"{name} out of range 0..{limit}")
    return array


def encode_data_packets(
    azimuth_cdeg: np.ndarray,
    distance_2mm: np.ndarray,
    reflectivity: np.ndarray,
    timestamp_us: np.ndarray,
    *,
    return_mode: int = RETURN_STRONGEST,
    product_id: int = PRODUCT_VLP16,
) -> np.ndarray:
    """Encode P data packets at once; returns a (P, 1206) uint8 array, one packet per row.

    ``azimuth_cdeg`` (P, 12) block azimuths in hundredths of a degree (0..35999);
    ``distance_2mm`` (P, 12, 32) raw distances in the packet's channel order (units of the model's
    distance resolution: 2 mm for VLP-16 and HDL-32E, 4 mm for VLP-32C; 0 = no return);
    ``reflectivity`` (P, 12, 32) uint8; ``timestamp_us`` (P,) microseconds past the top of the
    hour (0..3_599_999_999). For the VLP-16 a block's channels 0-15 are the first firing sequence
    and 16-31 the second. In dual-return mode the caller supplies the blocks in pairs (same
    azimuth; the sensor puts the last return in the even block and the strongest (or second
    strongest when they coincide) in the odd one, per the VLP-16 manual).
    """
    azimuth = np.asarray(azimuth_cdeg)
    if azimuth.ndim != 2:
        raise EncodeError(f"azimuth_cdeg must have shape (P, 12), got {azimuth.shape}")
    n = azimuth.shape[0]
    azimuth = _checked("azimuth_cdeg", azimuth, (n, BLOCKS_PER_PACKET), 35999)
    distance = _checked("distance_2mm", distance_2mm, (n, BLOCKS_PER_PACKET, 32), 0xFFFF)
    refl = _checked("reflectivity", reflectivity, (n, BLOCKS_PER_PACKET, 32), 0xFF)
    stamp = _checked("timestamp_us", timestamp_us, (n,), HOUR_US - 1)
    if not (0 <= return_mode <= 0xFF and 0 <= product_id <= 0xFF):
        raise EncodeError("return_mode and product_id must be single bytes")
    packets = np.zeros(n, dtype=PACKET_DTYPE)
    packets["blocks"]["flag"] = BLOCK_FLAG
    packets["blocks"]["azimuth"] = azimuth
    packets["blocks"]["channels"]["distance"] = distance
    packets["blocks"]["channels"]["reflectivity"] = refl
    packets["timestamp"] = stamp
    packets["return_mode"] = return_mode
    packets["product_id"] = product_id
    return packets.view(np.uint8).reshape(n, PACKET_SIZE)


def encode_position_packet(timestamp_us: int, nmea: bytes, *, pps_status: int = 2) -> bytes:
    """A 512-byte position packet: ``timestamp_us`` (microseconds past the hour) at byte 198,
    ``pps_status`` (0 absent, 1 synchronising, 2 locked, 3 error) at byte 202, ``nmea`` (the
    $GPRMC sentence, with or without CR LF, at most 128 bytes) from byte 206, zeros elsewhere."""
    if not 0 <= timestamp_us < HOUR_US:
        raise EncodeError(f"timestamp_us {timestamp_us} is not within one hour")
    if not 0 <= pps_status <= 0xFF:
        raise EncodeError(f"pps_status {pps_status} is not a byte")
    if len(nmea) > POSITION_NMEA_MAX:
        raise EncodeError(f"NMEA sentence of {len(nmea)} bytes exceeds {POSITION_NMEA_MAX}")
    packet = bytearray(POSITION_PACKET_SIZE)
    packet[POSITION_TIMESTAMP_OFFSET : POSITION_TIMESTAMP_OFFSET + 4] = int(timestamp_us).to_bytes(
        4, "little"
    )
    packet[POSITION_PPS_OFFSET] = pps_status
    packet[POSITION_NMEA_OFFSET : POSITION_NMEA_OFFSET + len(nmea)] = nmea
    return bytes(packet)


def resolve_hour_ns(timestamp_us: int, host_ns: int) -> int:
    """Scalar ``packet_time_ns`` in plain integers (for per-packet use in receive loops)."""
    candidate = host_ns - host_ns % HOUR_NS + timestamp_us * 1000
    delta = candidate - host_ns
    if delta > HOUR_NS // 2:
        return candidate - HOUR_NS
    if delta < -(HOUR_NS // 2):
        return candidate + HOUR_NS
    return candidate


def packet_time_ns(
    timestamp_us: int | np.ndarray, host_ns: int | np.ndarray
) -> np.int64 | np.ndarray:
    """Absolute UTC nanoseconds of a Velodyne stamp (microseconds past the top of the hour).

    The hour is taken from ``host_ns`` (UTC ns) and moved by one where that puts the result nearer
    the host time, so stamps on either side of an hour rollover resolve correctly as long as host
    and sensor clocks agree within half an hour. Works elementwise on arrays; returns int64.
    """
    if isinstance(timestamp_us, int) and isinstance(host_ns, int):
        return np.int64(resolve_hour_ns(timestamp_us, host_ns))
    stamp_ns = np.asarray(timestamp_us, dtype=np.int64) * 1000
    host = np.asarray(host_ns, dtype=np.int64)
    candidate = host - host % HOUR_NS + stamp_ns
    delta = candidate - host
    candidate = np.where(delta > HOUR_NS // 2, candidate - HOUR_NS, candidate)
    candidate = np.where(delta < -(HOUR_NS // 2), candidate + HOUR_NS, candidate)
    if candidate.ndim == 0:
        return np.int64(candidate)
    return candidate.astype(np.int64, copy=False)
