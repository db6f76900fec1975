"""The raw-stream message model: what each sensor puts on the wire, plus two stamps.

Every message carries
- ``host_ns``: the host receive time, int64 nanoseconds since the Unix epoch (UTC), taken by the
  live source the moment the bytes were read (for a replay: the recording's log time);
- ``sensor_ns``: the sensor's own stamp, int64 nanoseconds since the Unix epoch (UTC), decoded from
  the payload where the stream carries one (Velodyne microseconds past the hour, NMEA UTC, Xsens
  UtcTime, the camera's exposure time); where it carries none, it equals ``host_ns``.

Payloads are kept exactly as they came off the wire (the ROS velodyne driver's layering: record
raw, convert later), so a replay runs the very decoders a live run runs. Nothing here decodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

VELODYNE_DATA_PORT = 2368
VELODYNE_POSITION_PORT = 8308


@dataclass(frozen=True, slots=True)
class LidarPacket:
    """One Velodyne UDP payload: a 1206-byte data packet (port 2368) or a 512-byte position
    packet (port 8308)."""

    host_ns: int
    sensor_ns: int
    data: bytes
    port: int = VELODYNE_DATA_PORT


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """OpenCV pinhole intrinsics of the image actually delivered (pixels) and the distortion
    ``[k1, k2, p1, p2, k3]``; ``frame_id`` names the optical frame (x right, y down, z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    frame_id: str = "camera_optical"


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One encoded image (``format`` is ``"jpeg"`` or ``"png"``) with the calibration in force
    when it was taken; ``sensor_ns`` is the middle of the exposure."""

    host_ns: int
    sensor_ns: int
    data: bytes
    format: str
    calibration: CameraCalibration | None = None


@dataclass(frozen=True, slots=True)
class NmeaSentence:
    """One NMEA 0183 sentence as received, from ``$``/``!`` up to and excluding CR LF."""

    host_ns: int
    sensor_ns: int
    sentence: bytes


@dataclass(frozen=True, slots=True)
class XbusMessage:
    """One complete Xsens Xbus frame: preamble 0xFA, bus id, message id, length, payload and
    checksum, byte for byte."""

    host_ns: int
    sensor_ns: int
    frame: bytes


RawMessage = LidarPacket | CameraFrame | NmeaSentence | XbusMessage


class RawSink(Protocol):
    """Whatever consumes raw messages: the pipeline, the recorder, a test.

    Live sources and the replay engine both push into this one interface, so a replay runs
    exactly the code a live run does. ``push`` is called in host-time order per source.
    """

    def push(self, msg: RawMessage) -> None: ...
