"""Velodyne VLP-16 / VLP-32C / HDL-32E: laser tables, packet encoder and decoder, scan assembly,
position packets and the live UDP source."""

from drivers.velodyne.calibration import (
    BLOCKS_PER_PACKET,
    MODELS,
    PACKET_SIZE,
    POSITION_PACKET_SIZE,
    PRODUCT_HDL32E,
    PRODUCT_IDS,
    PRODUCT_VLP16,
    PRODUCT_VLP32C,
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    VLP16_FIRING_US,
    VLP16_SEQUENCE_US,
    LaserTable,
    table_for,
)
from drivers.velodyne.decoder import DecoderCounters, PointCloud, VelodyneDecoder
from drivers.velodyne.encoder import encode_data_packets, encode_position_packet, packet_time_ns
from drivers.velodyne.errors import EncodeError, PacketError, UnknownModelError, VelodyneError
from drivers.velodyne.position import PositionPacket, PpsStatus, parse_position_packet
from drivers.velodyne.scan import ScanAssembler
from drivers.velodyne.udp import UdpCounters, UdpSourceError, VelodyneUdpSource

__all__ = [
    "BLOCKS_PER_PACKET",
    "MODELS",
    "PACKET_SIZE",
    "POSITION_PACKET_SIZE",
    "PRODUCT_HDL32E",
    "PRODUCT_IDS",
    "PRODUCT_VLP16",
    "PRODUCT_VLP32C",
    "RETURN_DUAL",
    "RETURN_LAST",
    "RETURN_STRONGEST",
    "VLP16_FIRING_US",
    "VLP16_SEQUENCE_US",
    "DecoderCounters",
    "EncodeError",
    "LaserTable",
    "PacketError",
    "PointCloud",
    "PositionPacket",
    "PpsStatus",
    "ScanAssembler",
    "UdpCounters",
    "UdpSourceError",
    "UnknownModelError",
    "VelodyneDecoder",
    "VelodyneError",
    "VelodyneUdpSource",
    "encode_data_packets",
    "encode_position_packet",
    "packet_time_ns",
    "parse_position_packet",
    "table_for",
]
