"""ROS 2 message definitions (``ros2msg`` text, dependencies appended) of the recording.

Standard types where one exists, so ``ros2 bag`` and Foxglove read the file; two of our own,
``edge_msgs/msg/UdpPacket`` and ``edge_msgs/msg/XbusFrame``, for bytes that no standard type
carries (documented in docs/recording.md).
"""

from __future__ import annotations

_SEP = "=" * 80 + "\n"

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_ROI = (
    "MSG: sensor_msgs/RegionOfInterest\n"
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
)


def _with(main: str, *deps: str) -> str:
    return main + "".join(_SEP + d for d in deps)


VELODYNE_PACKET = "velodyne_msgs/msg/VelodynePacket"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
UDP_PACKET = "edge_msgs/msg/UdpPacket"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NMEA_SENTENCE = "nmea_msgs/msg/Sentence"
XBUS_FRAME = "edge_msgs/msg/XbusFrame"

#: name -> ros2msg definition text (with dependencies), as embedded in the MCAP schema records.
DEFINITIONS: dict[str, str] = {
    VELODYNE_PACKET: _with("builtin_interfaces/Time stamp\nuint8[1206] data\n", _TIME),
    VELODYNE_SCAN: _with(
        "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
        _HEADER,
        "MSG: velodyne_msgs/VelodynePacket\nbuiltin_interfaces/Time stamp\nuint8[1206] data\n",
        _TIME,
    ),
    UDP_PACKET: _with(
        "# One UDP payload exactly as received (a Velodyne position packet, or any datagram\n"
        "# that is not a 1206-byte data packet on the data port).\n"
        "builtin_interfaces/Time stamp  # sensor stamp\n"
        "uint16 port                    # UDP destination port\n"
        "uint8[] data                   # the payload, byte for byte\n",
        _TIME,
    ),
    COMPRESSED_IMAGE: _with(
        "std_msgs/Header header\nstring format\nuint8[] data\n", _HEADER, _TIME
    ),
    CAMERA_INFO: _with(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
        _HEADER,
        _TIME,
        _ROI,
    ),
    NMEA_SENTENCE: _with("std_msgs/Header header\nstring sentence\n", _HEADER, _TIME),
    XBUS_FRAME: _with(
        "# One Xsens Xbus frame exactly as received: preamble 0xFA, bus id, message id, length\n"
        "# (0xFF then two bytes for the extended form), payload, checksum.\n"
        "std_msgs/Header header  # stamp: the sensor time; frame_id: the IMU frame\n"
        "uint8[] data\n",
        _HEADER,
        _TIME,
    ),
}
