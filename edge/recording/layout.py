"""The recording layout: which raw message goes on which topic as which ROS 2 type, and back.

- ``/velodyne/packets``: velodyne_msgs/msg/VelodynePacket, 1206-byte data packets (port 2368)
- ``/velodyne/udp``: edge_msgs/msg/UdpPacket, position packets (port 8308) and odd datagrams
- ``/camera/camera_info``: sensor_msgs/msg/CameraInfo, the calibration, before each frame
- ``/camera/image/compressed``: sensor_msgs/msg/CompressedImage, JPEG or PNG frames
- ``/gnss/nmea``: nmea_msgs/msg/Sentence, NMEA 0183 sentences
- ``/imu/xbus``: edge_msgs/msg/XbusFrame, Xsens Xbus frames

Stamps: the MCAP log time (and publish time) is ``host_ns``; the message's own stamp
(``header.stamp`` or ``stamp``) is ``sensor_ns``. Foreign rosbag2 files that use the standard
types map the same way (``VelodyneScan`` is split into its packets).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from drivers.messages import (
    VELODYNE_DATA_PORT,
    CameraCalibration,
    CameraFrame,
    LidarPacket,
    NmeaSentence,
    RawMessage,
    XbusMessage,
)
from edge.recording import schemas as s

VELODYNE_PACKET_SIZE = 1206

TOPIC_VELODYNE_PACKETS = "/velodyne/packets"
TOPIC_VELODYNE_UDP = "/velodyne/udp"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_NMEA = "/gnss/nmea"
TOPIC_XBUS = "/imu/xbus"

TOPIC_SCHEMAS: dict[str, str] = {
    TOPIC_VELODYNE_PACKETS: s.VELODYNE_PACKET,
    TOPIC_VELODYNE_UDP: s.UDP_PACKET,
    TOPIC_CAMERA_INFO: s.CAMERA_INFO,
    TOPIC_IMAGE: s.COMPRESSED_IMAGE,
    TOPIC_NMEA: s.NMEA_SENTENCE,
    TOPIC_XBUS: s.XBUS_FRAME,
}

#: Schemas replay understands, also in foreign files.
REPLAYABLE_SCHEMAS = frozenset(
    {
        s.VELODYNE_PACKET,
        s.VELODYNE_SCAN,
        s.UDP_PACKET,
        s.CAMERA_INFO,
        s.COMPRESSED_IMAGE,
        s.NMEA_SENTENCE,
        s.XBUS_FRAME,
    }
)

ATTACHMENT_RIG = "rig.toml"
ATTACHMENT_CONFIG = "config.toml"
METADATA_NAME = "edge"
FORMAT_VERSION = "1"

_NS = 1_000_000_000


def stamp(ns: int) -> dict[str, int]:
    """int64 ns -> builtin_interfaces/Time (floor division, so negative times stay exact)."""
    return {"sec": ns // _NS, "nanosec": ns % _NS}


def stamp_ns(t: Any) -> int:
    return int(t.sec) * _NS + int(t.nanosec)


def _header(ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp(ns), "frame_id": frame_id}


def camera_info(cal: CameraCalibration, sensor_ns: int) -> dict[str, Any]:
    return {
        "header": _header(sensor_ns, cal.frame_id),
        "height": cal.height,
        "width": cal.width,
        "distortion_model": "plumb_bob",
        "d": list(cal.dist),
        "k": [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [cal.fx, 0.0, cal.cx, 0.0, 0.0, cal.fy, cal.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def calibration_from_info(info: Any) -> CameraCalibration:
    k = list(info.k)
    d = [float(v) for v in list(info.d)[:5]]
    d += [0.0] * (5 - len(d))
    return CameraCalibration(
        width=int(info.width),
        height=int(info.height),
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]),
        cy=float(k[5]),
        dist=(d[0], d[1], d[2], d[3], d[4]),
        frame_id=str(info.header.frame_id),
    )


def to_ros(msg: RawMessage) -> list[tuple[str, dict[str, Any]]]:
    """The (topic, ROS message as a dict) pairs that record ``msg``, in writing order."""
    match msg:
        case LidarPacket(sensor_ns=t, data=data, port=port):
            if port == VELODYNE_DATA_PORT and len(data) == VELODYNE_PACKET_SIZE:
                return [(TOPIC_VELODYNE_PACKETS, {"stamp": stamp(t), "data": data})]
            return [(TOPIC_VELODYNE_UDP, {"stamp": stamp(t), "port": port, "data": data})]
        case CameraFrame(sensor_ns=t, data=data, format=fmt, calibration=cal):
            image = {"header": _header(t, cal.frame_id if cal else ""), "format": fmt, "data": data}
            out = [] if cal is None else [(TOPIC_CAMERA_INFO, camera_info(cal, t))]
            return [*out, (TOPIC_IMAGE, image)]
        case NmeaSentence(sensor_ns=t, sentence=sentence):
            if b"\x00" in sentence:
                raise ValueError("an NMEA sentence cannot hold a NUL byte")
            # latin-1 maps every byte to one code point, so any byte string round-trips.
            return [
                (TOPIC_NMEA, {"header": _header(t, "gnss"), "sentence": sentence.decode("latin-1")})
            ]
        case XbusMessage(sensor_ns=t, frame=frame):
            return [(TOPIC_XBUS, {"header": _header(t, "imu"), "data": frame})]
    raise TypeError(f"not a raw message: {type(msg).__name__}")


@dataclass
class CameraState:
    """Replay state: the last calibration seen on a CameraInfo topic."""

    calibration: CameraCalibration | None = None


def from_ros(schema_name: str, ros: Any, log_time: int, camera: CameraState) -> list[RawMessage]:
    """Raw messages carried by one decoded ROS message (empty for CameraInfo, which only updates
    ``camera``)."""
    if schema_name == s.VELODYNE_PACKET:
        return [LidarPacket(log_time, stamp_ns(ros.stamp), bytes(ros.data))]
    if schema_name == s.VELODYNE_SCAN:
        return [LidarPacket(log_time, stamp_ns(p.stamp), bytes(p.data)) for p in ros.packets]
    if schema_name == s.UDP_PACKET:
        return [LidarPacket(log_time, stamp_ns(ros.stamp), bytes(ros.data), int(ros.port))]
    if schema_name == s.CAMERA_INFO:
        camera.calibration = calibration_from_info(ros)
        return []
    if schema_name == s.COMPRESSED_IMAGE:
        fmt = str(ros.format).lower()
        fmt = "png" if "png" in fmt else "jpeg"
        t = stamp_ns(ros.header.stamp)
        return [CameraFrame(log_time, t, bytes(ros.data), fmt, camera.calibration)]
    if schema_name == s.NMEA_SENTENCE:
        t = stamp_ns(ros.header.stamp)
        return [NmeaSentence(log_time, t, str(ros.sentence).encode("latin-1"))]
    if schema_name == s.XBUS_FRAME:
        return [XbusMessage(log_time, stamp_ns(ros.header.stamp), bytes(ros.data))]
    raise ValueError(f"schema {schema_name} carries no raw stream")
