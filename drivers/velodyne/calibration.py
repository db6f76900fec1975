"""Velodyne laser tables and packet-format constants, as data.

Sources: the VLP-16, VLP-32C and HDL-32E user manuals (elevation and azimuth-offset tables, the
firing timing) and the ROS ``velodyne_pointcloud`` / ``velodyne_decoder`` calibration tables.

Conventions (all per laser, indexed by the channel's laser id as it appears in a packet):

- ``elevation_deg``: vertical angle of the beam, degrees, positive up.
- ``azimuth_offset_deg``: the manual's azimuth offset, degrees, *added* to the block azimuth (the
  ROS ``rot_correction`` is its negative, in radians).
- ``vert_offset_m`` / ``horiz_offset_m``: the ROS ``vert_offset_correction`` /
  ``horiz_offset_correction`` in metres: the height of each beam's origin above the sensor origin
  (VLP-16 manual table "Vertical Correction", 11.2 mm ... -11.2 mm; equally for the VLP-32C and the
  HDL-32E, values as in the VeloView / ``velodyne_decoder`` calibration database). A point is
  ``x = r cos(el) cos(az)``, ``y = -r cos(el) sin(az)``, ``z = r sin(el) + vert_offset`` (plus the
  horizontal offset terms of the ROS driver, zero for these three models).
- ``ring``: the laser's rank by elevation, bottom 0 (the ROS / ``velodyne_decoder`` ring).
- ``channel_time_us`` (32,): when each channel record of a data block fires, microseconds after
  the first firing of that block; ``block_us`` is the time from one block to the next in
  single-return mode (in dual-return mode a pair of blocks shares one firing time). The azimuth
  of a channel is interpolated between its block's azimuth and the next block's (the next pair's
  in dual-return mode) in proportion ``channel_time_us / block_us`` (VLP-16 manual, "Precise
  Azimuth Calculation"; HDL-32E lasers fire one after another every 1.152 us, VLP-32C lasers in
  pairs every 2.304 us).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.velodyne.errors import UnknownModelError

PACKET_SIZE = 1206
"""Bytes in one data packet's UDP payload (port 2368)."""
POSITION_PACKET_SIZE = 512
"""Bytes in one position (telemetry) packet's UDP payload (port 8308)."""
BLOCKS_PER_PACKET = 12
BLOCK_SIZE = 100
CHANNELS_PER_BLOCK = 32
BLOCK_FLAG = 0xEEFF
"""The block header bytes FF EE read as a little-endian uint16 (upper bank)."""
BLOCK_FLAG_BYTES = b"\xff\xee"
TIMESTAMP_OFFSET = 1200
RETURN_MODE_OFFSET = 1204
PRODUCT_ID_OFFSET = 1205

RETURN_STRONGEST = 0x37
RETURN_LAST = 0x38
RETURN_DUAL = 0x39
RETURN_MODE_NAMES = {RETURN_STRONGEST: "strongest", RETURN_LAST: "last", RETURN_DUAL: "dual"}

PRODUCT_HDL32E = 0x21
PRODUCT_VLP16 = 0x22
PRODUCT_VLP32C = 0x28
PRODUCT_IDS = {"HDL-32E": PRODUCT_HDL32E, "VLP-16": PRODUCT_VLP16, "VLP-32C": PRODUCT_VLP32C}
MODELS = tuple(PRODUCT_IDS)

VLP16_FIRING_US = 2.304
"""Microseconds between two consecutive laser firings of a VLP-16 (and VLP-32C)."""
VLP16_SEQUENCE_US = 55.296
"""Microseconds of one VLP-16 firing sequence (16 firings + recharge); two per data block."""
VLP32C_FIRING_US = 2.304
VLP32C_SEQUENCE_US = 55.296
HDL32E_FIRING_US = 1.152
HDL32E_SEQUENCE_US = 46.080

AZIMUTH_UNITS = 36000
"""Block azimuths are in hundredths of a degree, 0..35999."""

_VLP16_ELEVATION_DEG = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
# fmt: off
_VLP16_VERT_OFFSET_MM = (
    11.2298, -0.7315, 9.6757, -2.1964, 8.1465, -3.6666, 6.6379, -5.1459,
    5.1459, -6.6379, 3.6666, -8.1465, 2.1964, -9.6757, 0.7315, -11.2298,
)
_VLP32C_VERT_OFFSET_MM = (
    19.7714, 0.7401, 1.2340, 11.8694, 8.4801, 0.0, 0.4936, 6.5965,
    5.3970, -0.2464, 0.2464, 4.5672, 3.9580, -0.9866, -0.4936, 2.9649,
    3.4613, -1.2340, -0.7401, 2.7174, 2.4693, -2.4693, -1.7274, 1.9751,
    2.2221, -5.2061, -3.4613, 1.7274, 1.4806, -11.3610, -7.7306, 0.9866,
)
_HDL32E_VERT_OFFSET_MM = (
    17.17, 4.76, 16.27, 4.07, 15.40, 3.38, 14.54, 2.70,
    13.71, 2.02, 12.89, 1.35, 12.09, 0.67, 11.31, 0.0,
    10.54, -0.67, 9.78, -1.35, 9.04, -2.02, 8.30, -2.70,
    7.58, -3.38, 6.86, -4.07, 6.15, -4.76, 5.45, -5.45,
)
_VLP32C_ELEVATION_DEG = (
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843,
    -7.254, 0.333, -0.333, -6.148, -5.333, 1.333, 0.667, -4.0,
    -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667,
    -3.0, 7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333,
)
_VLP32C_AZIMUTH_OFFSET_DEG = (
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4,
    1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4,
    1.4, -4.2, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
    1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
)
_HDL32E_ELEVATION_DEG = (
    -30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33,
    -25.33, -4.00, -24.00, -2.67, -22.67, -1.33, -21.33, 0.00,
    -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33,
    -14.67, 6.67, -13.33, 8.00, -12.00, 9.33, -10.67, 10.67,
)
# fmt: on


def _frozen(values: object, dtype: type = np.float64) -> np.ndarray:
    array = np.array(values, dtype=dtype)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class LaserTable:
    """The geometry and timing of one sensor model; see the module docstring for units."""

    model: str
    elevation_deg: np.ndarray
    azimuth_offset_deg: np.ndarray
    vert_offset_m: np.ndarray
    horiz_offset_m: np.ndarray
    distance_resolution_m: float
    """Metres per raw distance unit: 0.002 (VLP-16, HDL-32E), 0.004 (VLP-32C)."""
    firing_us: float
    """Microseconds between consecutive firings."""
    sequence_us: float
    """Microseconds of one firing sequence."""
    channel_time_us: np.ndarray
    block_us: float
    product_id: int
    ring: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = len(self.elevation_deg)
        for name in ("azimuth_offset_deg", "vert_offset_m", "horiz_offset_m"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"LaserTable {self.model}: {name} must have {n} entries")
        if len(self.channel_time_us) != CHANNELS_PER_BLOCK:
            raise ValueError(f"LaserTable {self.model}: channel_time_us must have 32 entries")
        ring = np.empty(n, dtype=np.uint16)
        ring[np.argsort(np.asarray(self.elevation_deg), kind="stable")] = np.arange(n)
        ring.setflags(write=False)
        object.__setattr__(self, "ring", ring)

    @property
    def n_lasers(self) -> int:
        return len(self.elevation_deg)


def _vlp16() -> LaserTable:
    channel = np.arange(CHANNELS_PER_BLOCK)
    return LaserTable(
        model="VLP-16",
        elevation_deg=_frozen(_VLP16_ELEVATION_DEG),
        azimuth_offset_deg=_frozen(np.zeros(16)),
        vert_offset_m=_frozen(np.array(_VLP16_VERT_OFFSET_MM) * 1e-3),
        horiz_offset_m=_frozen(np.zeros(16)),
        distance_resolution_m=0.002,
        firing_us=VLP16_FIRING_US,
        sequence_us=VLP16_SEQUENCE_US,
        channel_time_us=_frozen(
            (channel // 16) * VLP16_SEQUENCE_US + (channel % 16) * VLP16_FIRING_US
        ),
        block_us=2 * VLP16_SEQUENCE_US,
        product_id=PRODUCT_VLP16,
    )


def _vlp32c() -> LaserTable:
    channel = np.arange(CHANNELS_PER_BLOCK)
    return LaserTable(
        model="VLP-32C",
        elevation_deg=_frozen(_VLP32C_ELEVATION_DEG),
        azimuth_offset_deg=_frozen(_VLP32C_AZIMUTH_OFFSET_DEG),
        vert_offset_m=_frozen(np.array(_VLP32C_VERT_OFFSET_MM) * 1e-3),
        horiz_offset_m=_frozen(np.zeros(32)),
        distance_resolution_m=0.004,
        firing_us=VLP32C_FIRING_US,
        sequence_us=VLP32C_SEQUENCE_US,
        channel_time_us=_frozen((channel // 2) * VLP32C_FIRING_US),
        block_us=VLP32C_SEQUENCE_US,
        product_id=PRODUCT_VLP32C,
    )


def _hdl32e() -> LaserTable:
    channel = np.arange(CHANNELS_PER_BLOCK)
    return LaserTable(
        model="HDL-32E",
        elevation_deg=_frozen(_HDL32E_ELEVATION_DEG),
        azimuth_offset_deg=_frozen(np.zeros(32)),
        vert_offset_m=_frozen(np.array(_HDL32E_VERT_OFFSET_MM) * 1e-3),
        horiz_offset_m=_frozen(np.zeros(32)),
        distance_resolution_m=0.002,
        firing_us=HDL32E_FIRING_US,
        sequence_us=HDL32E_SEQUENCE_US,
        channel_time_us=_frozen(channel * HDL32E_FIRING_US),
        block_us=HDL32E_SEQUENCE_US,
        product_id=PRODUCT_HDL32E,
    )


def table_for(model: str) -> LaserTable:
    """The laser table of ``model`` ("VLP-16", "VLP-32C" or "HDL-32E").

    Raises ``UnknownModelError`` (a ``VelodyneError`` and ``ValueError``) naming the known models.
    A custom calibration is a ``dataclasses.replace`` of one of these.
    """
    builders = {"VLP-16": _vlp16, "VLP-32C": _vlp32c, "HDL-32E": _hdl32e}
    if model not in builders:
        raise UnknownModelError(f"unknown Velodyne model {model!r}; known: {', '.join(MODELS)}")
    return builders[model]()
