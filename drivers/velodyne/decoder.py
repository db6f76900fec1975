"""Vectorised Velodyne data-packet decoding (VLP-16, VLP-32C, HDL-32E) and scan assembly.

A batch of data packets is stacked into one (P, 1206) uint8 array and decoded with numpy; the
only per-packet Python work is gathering the bytes. Conventions, chosen to equal the ROS
velodyne driver and ``velodyne_decoder`` point for point:

- azimuth: a channel's azimuth is its block azimuth plus the rotation since the block's first
  firing, at the packet's mean rotation rate (last block azimuth minus first over the time
  between their firings: the VLP-16 manual's "Precision Azimuth Calculation"), rounded to whole
  hundredths of a degree as the ROS driver and ``velodyne_decoder`` do, plus the laser's azimuth
  offset;
- LiDAR frame: azimuth 0 along +x, growing clockwise seen from above:
  ``x = r cos(el) cos(az)``, ``y = -r cos(el) sin(az)``, ``z = r sin(el) + vert_offset``;
- range: ``r = distance * resolution``; zero distances (no return) and ``r`` outside
  ``[min_range_m, max_range_m]`` are dropped;
- time: ``t_ns = packet.sensor_ns + block firing time + channel firing time`` (the packet stamp
  is the first firing of block 0; in dual-return mode a block pair shares one firing time);
- ``return_index``: 0 for the only return in strongest/last mode; in dual-return mode 0 for the
  strongest return (odd block) and 1 for the last return (even block); where both blocks hold the
  same distance the last-return duplicate is dropped and the point keeps ``return_index`` 0.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from drivers.messages import LidarPacket
from drivers.velodyne.calibration import (
    AZIMUTH_UNITS,
    BLOCK_FLAG,
    BLOCKS_PER_PACKET,
    CHANNELS_PER_BLOCK,
    PACKET_SIZE,
    POSITION_PACKET_SIZE,
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    LaserTable,
    table_for,
)
from drivers.velodyne.encoder import PACKET_DTYPE
from drivers.velodyne.errors import PacketError

log = logging.getLogger(__name__)

CHUNK_PACKETS = 256
"""Packets decoded per numpy pass: big enough to amortise numpy's per-call cost, small enough
that the intermediate arrays stay in the CPU cache."""


@dataclass(frozen=True, slots=True, eq=False)
class PointCloud:
    """Decoded points, all arrays of one length N, in the LiDAR frame (see the module docstring).

    ``x, y, z`` float32 metres; ``intensity`` uint8 (calibrated reflectivity 0..255); ``ring``
    uint16 laser rank by elevation, bottom 0; ``t_ns`` int64 UTC ns of the firing;
    ``azimuth_deg`` float32 degrees [0, 360) of the beam (firing azimuth plus laser offset);
    ``return_index`` uint8 (0 strongest or only return, 1 last return in dual mode).
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    t_ns: np.ndarray
    azimuth_deg: np.ndarray
    return_index: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float32 metres."""
        return np.column_stack((self.x, self.y, self.z))

    @staticmethod
    def empty() -> PointCloud:
        return PointCloud(
            x=np.empty(0, np.float32),
            y=np.empty(0, np.float32),
            z=np.empty(0, np.float32),
            intensity=np.empty(0, np.uint8),
            ring=np.empty(0, np.uint16),
            t_ns=np.empty(0, np.int64),
            azimuth_deg=np.empty(0, np.float32),
            return_index=np.empty(0, np.uint8),
        )

    @staticmethod
    def concatenate(clouds: Sequence[PointCloud]) -> PointCloud:
        if not clouds:
            return PointCloud.empty()
        names = [f.name for f in fields(PointCloud)]
        return PointCloud(**{n: np.concatenate([getattr(c, n) for c in clouds]) for n in names})


@dataclass(slots=True)
class DecoderCounters:
    """What the decoder has seen since it was made: ``packets`` handed in, ``decoded`` packets that
    gave points, ``bad_length`` (not 1206 bytes), ``bad_flag`` (a block without FF EE: the packet is
    dropped), ``product_mismatch`` (product byte differs from the configured model; still decoded),
    ``unknown_return_mode`` (decoded as single return), ``position_packets`` (512-byte position
    packets handed in: skipped, not an error), ``points`` emitted."""

    packets: int = 0
    decoded: int = 0
    bad_length: int = 0
    bad_flag: int = 0
    product_mismatch: int = 0
    unknown_return_mode: int = 0
    position_packets: int = 0
    points: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@functools.cache
def _trig_tables() -> tuple[np.ndarray, np.ndarray]:
    """cos and sin (float32) of every azimuth in hundredths of a degree, 0..35999."""
    angle = np.arange(AZIMUTH_UNITS) * (np.pi / 18000.0)
    return np.cos(angle).astype(np.float32), np.sin(angle).astype(np.float32)


@functools.cache
def _raw_limits(resolution_m: float, min_range_m: float, max_range_m: float) -> tuple[int, int]:
    """The raw distances (> 0) whose float32 range lies in [min, max], as (first, last); an
    empty interval (1, 0) when none does."""
    r = np.arange(65536, dtype=np.float32) * np.float32(resolution_m)
    keep = (r >= np.float32(min_range_m)) & (r <= np.float32(max_range_m))
    keep[0] = False
    kept = np.flatnonzero(keep)
    return (int(kept[0]), int(kept[-1])) if len(kept) else (1, 0)


class _Geometry:
    """Per-channel constants of a table, laid out for the 32 channel records of a block."""

    def __init__(self, table: LaserTable) -> None:
        channel = np.arange(CHANNELS_PER_BLOCK)
        laser = channel % table.n_lasers
        elevation = np.radians(np.asarray(table.elevation_deg, np.float64))[laser]
        offset = np.radians(np.asarray(table.azimuth_offset_deg, np.float64))[laser]
        self.cos_el = np.cos(elevation).astype(np.float32)
        self.sin_el = np.sin(elevation).astype(np.float32)
        self.vert = np.asarray(table.vert_offset_m, np.float32)[laser]
        self.horiz = np.asarray(table.horiz_offset_m, np.float32)[laser]
        self.has_horiz = bool(np.any(self.horiz != 0))
        self.cos_off = np.cos(offset).astype(np.float32)
        self.sin_off = np.sin(offset).astype(np.float32)
        self.has_offset = bool(np.any(offset != 0))
        self.offset_cdeg = np.asarray(table.azimuth_offset_deg, np.float64)[laser] * 100.0
        self.ring = np.asarray(table.ring, np.uint16)[laser]
        self.channel_ns = np.rint(np.asarray(table.channel_time_us) * 1000).astype(np.int64)
        self.block_ns = round(table.block_us * 1000)
        # firing times (s, float32) of group g (block, or block pair in dual mode), channel j
        firing_s = (
            np.arange(BLOCKS_PER_PACKET)[:, None] * table.block_us
            + np.asarray(table.channel_time_us)[None, :]
        ) * 1e-6
        firing_f32 = firing_s.astype(np.float32)
        self.dt_s = firing_f32 - firing_f32[:, :1]
        self.block_numbers = np.arange(BLOCKS_PER_PACKET, dtype=np.intp)[None, :]
        self.block_offset_ns = np.repeat(
            np.arange(BLOCKS_PER_PACKET, dtype=np.int64) * self.block_ns, CHANNELS_PER_BLOCK
        )
        self.duration_single = firing_f32[BLOCKS_PER_PACKET - 1, 0] - firing_f32[0, 0]
        self.duration_dual = firing_f32[(BLOCKS_PER_PACKET - 1) // 2, 0] - firing_f32[0, 0]
        self.resolution = np.float32(table.distance_resolution_m)
        self.cos_table, self.sin_table = _trig_tables()


class VelodyneDecoder:
    """Decode batches of data packets of one configured model into a ``PointCloud``.

    ``model`` is the rig's ``lidar.model``; a packet whose product byte disagrees is decoded as
    configured and counted (early VLP-16 firmware reports 0x21). ``table`` overrides the laser
    table (a calibrated unit). ``counters`` (``DecoderCounters``) accumulate over calls.
    """

    def __init__(
        self,
        model: str = "VLP-16",
        *,
        min_range_m: float = 0.4,
        max_range_m: float = 130.0,
        table: LaserTable | None = None,
    ) -> None:
        self.table = table if table is not None else table_for(model)
        self.model = self.table.model
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.counters = DecoderCounters()
        self._geometry = _Geometry(self.table)
        self._raw_min, self._raw_max = _raw_limits(
            float(self.table.distance_resolution_m), self.min_range_m, self.max_range_m
        )

    def decode(self, packets: Sequence[LidarPacket]) -> PointCloud:
        """Decode a batch of data packets at once (one rotation or more is efficient).

        Bad packets are counted and skipped; they never cost the rest of the batch.
        """
        self.counters.packets += len(packets)
        datas: list[bytes] = []
        stamps: list[int] = []
        position = 0
        for packet in packets:
            size = len(packet.data)
            if size == PACKET_SIZE:
                datas.append(packet.data)
                stamps.append(packet.sensor_ns)
            elif size == POSITION_PACKET_SIZE:
                position += 1
        self.counters.position_packets += position
        self.counters.bad_length += len(packets) - len(datas) - position
        if not datas:
            return PointCloud.empty()
        raw = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(len(datas), PACKET_SIZE)
        return self.decode_array(raw, np.asarray(stamps, dtype=np.int64))

    def decode_array(self, raw: np.ndarray, sensor_ns: np.ndarray) -> PointCloud:
        """Decode a (P, 1206) uint8 array of data packets whose first firings are at
        ``sensor_ns`` (P,) int64 UTC ns. Counts bad flags, product and return-mode anomalies.

        Large batches are worked through in chunks of ``CHUNK_PACKETS`` to stay in cache."""
        raw = np.ascontiguousarray(raw, dtype=np.uint8)
        if raw.ndim != 2 or raw.shape[1] != PACKET_SIZE:
            raise PacketError(f"expected a (P, {PACKET_SIZE}) uint8 array, got {raw.shape}")
        sensor_ns = np.asarray(sensor_ns, dtype=np.int64)
        if sensor_ns.shape != (len(raw),):
            raise PacketError(f"sensor_ns must have shape ({len(raw)},), got {sensor_ns.shape}")
        if len(raw) <= CHUNK_PACKETS:
            return self._decode_chunk(raw, sensor_ns)
        return PointCloud.concatenate(
            [
                self._decode_chunk(raw[i : i + CHUNK_PACKETS], sensor_ns[i : i + CHUNK_PACKETS])
                for i in range(0, len(raw), CHUNK_PACKETS)
            ]
        )

    def _decode_chunk(self, raw: np.ndarray, sensor_ns: np.ndarray) -> PointCloud:
        geo = self._geometry
        packets = raw.view(PACKET_DTYPE).reshape(len(raw))
        blocks = packets["blocks"]
        flags_ok = np.all(blocks["flag"] == BLOCK_FLAG, axis=1)
        n_bad = int(len(raw) - np.count_nonzero(flags_ok))
        if n_bad:
            self.counters.bad_flag += n_bad
            log.log(
                logging.WARNING if self.counters.bad_flag == n_bad else logging.DEBUG,
                "dropped %d Velodyne data packets with a bad block flag (%d so far)",
                n_bad,
                self.counters.bad_flag,
            )
            packets = packets[flags_ok]
            sensor_ns = sensor_ns[flags_ok]
            blocks = packets["blocks"]
        n = len(packets)
        if n == 0:
            return PointCloud.empty()
        product = packets["product_id"]
        mismatched = product != self.table.product_id
        if mismatched.any():
            if self.counters.product_mismatch == 0:
                log.warning(
                    "Velodyne product id 0x%02x differs from the configured %s (0x%02x); "
                    "decoding as configured (early VLP-16 firmware reports 0x21)",
                    int(product[np.argmax(mismatched)]),
                    self.model,
                    self.table.product_id,
                )
            self.counters.product_mismatch += int(np.count_nonzero(mismatched))
        mode = packets["return_mode"]
        dual = mode == RETURN_DUAL
        known = dual | (mode == RETURN_STRONGEST) | (mode == RETURN_LAST)
        self.counters.unknown_return_mode += int(n - np.count_nonzero(known))
        any_dual = bool(dual.any())

        azimuth = blocks["azimuth"]  # (n, 12) hundredths of a degree
        # the packet's mean rotation rate (cdeg/s, float32), as velodyne_decoder computes it
        turned = (azimuth[:, -1].astype(np.int32) - azimuth[:, 0]) % AZIMUTH_UNITS
        rate = turned.astype(np.float32) / geo.duration_single
        if any_dual:
            rate = np.where(dual, turned.astype(np.float32) / geo.duration_dual, rate)

        distance = np.ascontiguousarray(blocks["channels"]["distance"])  # (n, 12, 32) raw units
        keep = (distance >= self._raw_min) & (distance <= self._raw_max)
        if any_dual:
            # dual: even block = last return, odd block = strongest; drop a last return that
            # repeats the strongest one
            same = distance[:, 0::2, :] == distance[:, 1::2, :]
            keep[:, 0::2, :] &= ~(same & dual[:, None, None])
        flat = np.flatnonzero(keep)
        if len(flat) == 0:
            self.counters.decoded += n
            return PointCloud.empty()
        channel = flat & 31
        block_flat = flat >> 5
        packet_index = block_flat // BLOCKS_PER_PACKET

        # interpolated azimuth: float32 arithmetic in velodyne_decoder's order, so that its
        # rounding (half away from zero, to whole hundredths of a degree) agrees bit for bit
        if any_dual:
            group = np.where(dual[:, None], geo.block_numbers // 2, geo.block_numbers).ravel()
            dt = np.take(geo.dt_s.ravel(), np.take(group, block_flat) * 32 + channel)
            block_ns = np.take(group, block_flat) * geo.block_ns
        else:
            dt = np.take(geo.dt_s.ravel(), flat % (BLOCKS_PER_PACKET * 32))
            block_ns = np.take(geo.block_offset_ns, flat % (BLOCKS_PER_PACKET * 32))
        az_f = np.take(azimuth.ravel(), block_flat).astype(np.float32)
        az_f += np.take(rate, packet_index) * dt
        az_f += np.float32(AZIMUTH_UNITS + 0.5)
        az_cdeg = np.floor(az_f).astype(np.int32)
        az_cdeg %= AZIMUTH_UNITS
        cos_a = np.take(geo.cos_table, az_cdeg)
        sin_a = np.take(geo.sin_table, az_cdeg)
        if geo.has_offset:
            cos_o = np.take(geo.cos_off, channel)
            sin_o = np.take(geo.sin_off, channel)
            cos_a, sin_a = cos_a * cos_o - sin_a * sin_o, sin_a * cos_o + cos_a * sin_o
        r = np.take(distance.ravel(), flat).astype(np.float32)
        r *= geo.resolution
        xy = r * np.take(geo.cos_el, channel)
        x = xy * cos_a
        y = xy * sin_a
        np.negative(y, out=y)
        if geo.has_horiz:
            horiz = np.take(geo.horiz, channel)
            x += horiz * sin_a
            y += horiz * cos_a
        z = r * np.take(geo.sin_el, channel)
        z += np.take(geo.vert, channel)

        t_ns = np.take(sensor_ns, packet_index)
        t_ns += block_ns
        t_ns += np.take(geo.channel_ns, channel)
        if geo.has_offset:
            azimuth_deg = (az_cdeg + np.take(geo.offset_cdeg, channel)) % AZIMUTH_UNITS * 0.01
        else:
            azimuth_deg = az_cdeg * np.float32(0.01)
        if any_dual:
            return_index = (np.take(dual, packet_index) & (block_flat % 2 == 0)).view(np.uint8)
        else:
            return_index = np.zeros(len(flat), np.uint8)
        reflectivity = np.ascontiguousarray(blocks["channels"]["reflectivity"]).ravel()
        cloud = PointCloud(
            x=x.astype(np.float32),
            y=y.astype(np.float32),
            z=z.astype(np.float32),
            intensity=np.take(reflectivity, flat),
            ring=np.take(geo.ring, channel),
            t_ns=t_ns,
            azimuth_deg=azimuth_deg.astype(np.float32),
            return_index=return_index,
        )
        self.counters.decoded += n
        self.counters.points += len(cloud)
        return cloud
