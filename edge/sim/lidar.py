"""Simulated Velodyne VLP-16: the real firing sequence, ray casting, noise, real packets.

Timing (VLP-16 manual): 16 lasers fire 2.304 us apart, a firing sequence takes 55.296 us, a data
block holds two sequences and a packet twelve blocks (1.327104 ms, ~753.5 packets/s in strongest-
return mode). The rotor turns at ``rpm`` (600 default), so every firing has its own azimuth and
its own vehicle pose (motion during the sweep is in the data, as on a real drive).

Each return gets datasheet range noise (Gaussian, ``range_sigma_m``), mixed pixels where the
beam footprint straddles a stem silhouette (the range is the energy-weighted mean of the stem and
the surface behind when they lie within ``mix_window_m``; the stronger one otherwise), random and
range/reflectivity dependent dropouts, and is quantised to 2 mm. Packets are written by
``drivers.velodyne.encoder`` (flag 0xFFEE, azimuth x100, 2 mm distances, reflectivity,
microseconds past the hour, return mode 0x37, product id 0x22); position packets (UDP 8308)
carry a $GPRMC sentence once a second.

Frames: LiDAR frame as the ROS driver and velodyne_decoder (azimuth 0 along +x, clockwise seen
from above: y = -r cos(elev) sin(az)); site ENU metres; times int64 ns since the Unix epoch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.messages import VELODYNE_POSITION_PORT, LidarPacket
from drivers.velodyne.calibration import (
    BLOCKS_PER_PACKET,
    CHANNELS_PER_BLOCK,
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    table_for,
)
from drivers.velodyne.encoder import HOUR_US, encode_data_packets, encode_position_packet
from edge.sim.raycast import KIND_SHRUB, BeamModel, RayCaster
from edge.sim.scene import Scene
from edge.sim.trajectory import PoseTable, Trajectory

SEQUENCE_NS = 55_296
FIRING_NS = 2_304
BLOCK_NS = 2 * SEQUENCE_NS
PACKET_NS = BLOCKS_PER_PACKET * BLOCK_NS  # 1_327_104 ns
LASERS = 16
_DIST_UNIT_M = 0.002
RETURN_MODES = {"strongest": RETURN_STRONGEST, "last": RETURN_LAST, "dual": RETURN_DUAL}


@dataclass(frozen=True)
class LidarParams:
    """Sensor and defect knobs. Ranges in metres, probabilities 0..1."""

    rpm: float = 600.0
    range_sigma_m: float = 0.03
    min_range_m: float = 0.9
    max_range_m: float = 100.0
    dropout_prob: float = 0.01
    mix_window_m: float = 10.0
    mixed_pixels: bool = True
    return_mode: str = "strongest"  # strongest (0x37) | last (0x38) | dual (0x39)
    crowns: bool = True  # foliage returns from the crowns
    latency_ms: tuple[float, float] = (0.2, 2.0)


class LidarSimulator:
    """Makes the LidarPacket messages of a run, chunk by chunk, in time order.

    ``R_base_lidar`` / ``xyz_base_lidar``: the LiDAR mount from the rig; ``start_ns``: the UTC
    time of the run's t = 0; ``rng``: the noise stream (lane-specific); ``rmc_at(t_ns)``: the
    $GPRMC sentence (bytes without CR LF) the GNSS receiver feeds the sensor at a second mark.
    """

    def __init__(
        self,
        scene: Scene,
        traj: Trajectory,
        R_base_lidar: np.ndarray,
        xyz_base_lidar: np.ndarray,
        start_ns: int,
        rng: np.random.Generator,
        params: LidarParams | None = None,
        rmc_at: Callable[[int], bytes] | None = None,
    ) -> None:
        self.params = params or LidarParams()
        if self.params.return_mode not in RETURN_MODES:
            raise ValueError(f"return_mode must be one of {', '.join(RETURN_MODES)}, "
                             f"got {self.params.return_mode!r}")
        self.traj = traj
        self.R_bl = np.asarray(R_base_lidar, dtype=np.float64)
        self.t_bl = np.asarray(xyz_base_lidar, dtype=np.float64)
        self.start_ns = int(start_ns)
        self.rng = rng
        self.rmc_at = rmc_at
        table = table_for("VLP-16")
        self.elev = np.deg2rad(np.asarray(table.elevation_deg, dtype=np.float64))
        self._cos_el = np.cos(self.elev)
        self._sin_el = np.sin(self.elev)
        self.caster = RayCaster(scene, max_range_m=self.params.max_range_m * 1.2,
                                beam=BeamModel(), shrub_seed_rng=rng, crowns=self.params.crowns)
        self.az0_deg = float(rng.uniform(0.0, 360.0))
        self.deg_per_ns = 360.0 * self.params.rpm / 60.0 * 1e-9
        self._last_host = -1
        # channel c of a block fires at (c // 16) * 55.296 us + (c % 16) * 2.304 us
        ch = np.arange(CHANNELS_PER_BLOCK)
        self._ch_offset_ns = (ch // LASERS) * SEQUENCE_NS + (ch % LASERS) * FIRING_NS
        self._ch_laser = ch % LASERS

    @property
    def packet_ns(self) -> int:
        """Time one data packet covers: 12 firing blocks, or 6 in dual-return mode (each block
        pair holds the last and the strongest return of one firing block)."""
        return PACKET_NS // 2 if self.params.return_mode == "dual" else PACKET_NS

    def packet_index_range(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """Indices k of the packets whose first firing is in [t0, t1) ns after the start."""
        k0 = -(-int(t0_ns) // self.packet_ns)
        k1 = -(-int(t1_ns) // self.packet_ns)
        return np.arange(k0, k1, dtype=np.int64)

    def data_packets(self, t0_ns: int, t1_ns: int) -> list[LidarPacket]:
        """The data packets (port 2368) first-firing in [t0, t1) ns after the start."""
        k = self.packet_index_range(t0_ns, t1_ns)
        if k.size == 0:
            return []
        p = self.params
        dual = p.return_mode == "dual"
        nfb = BLOCKS_PER_PACKET // 2 if dual else BLOCKS_PER_PACKET  # firing blocks per packet
        # firing times (P, nfb, 32) in ns after the start
        fire = (
            k[:, None, None] * self.packet_ns
            + np.arange(nfb)[None, :, None] * BLOCK_NS
            + self._ch_offset_ns[None, None, :]
        )
        t_s = fire.ravel() * 1e-9  # s after the start
        az_deg = self.az0_deg + fire.ravel().astype(np.float64) * self.deg_per_ns
        az = np.deg2rad(az_deg % 360.0).astype(np.float32)  # float32 trig: fast, 1e-7 rad
        n_col = len(k) * nfb * CHANNELS_PER_BLOCK // LASERS
        laser = np.tile(self._ch_laser, len(k) * nfb)
        ce, se = self._cos_el[laser], self._sin_el[laser]
        xl = (ce * np.cos(az)).astype(np.float64).reshape(n_col, LASERS)  # LiDAR-frame rays
        yl = (-ce * np.sin(az)).astype(np.float64).reshape(n_col, LASERS)
        se = se.reshape(n_col, LASERS)
        # the vehicle pose per firing sequence (column) and its rate: every firing's origin
        # is the column's lever-arm point moved on linearly to that firing's time; the ray
        # directions use the column's attitude at its middle firing (within 35 us of every
        # firing: < 1e-5 rad at any plausible turn rate)
        table = PoseTable(self.traj, t_s[0], t_s[-1] + 1e-3)
        t_col = fire.reshape(-1, LASERS)[:, 0] * 1e-9
        pc, Rc, dpc, dRc = table.columns(t_col)
        Rm = Rc.reshape(-1, 3, 3)
        dRm = dRc.reshape(-1, 3, 3)
        o_col = pc + Rm @ self.t_bl                         # (C, 3) lidar origin
        do_col = dpc + dRm @ self.t_bl                      # (C, 3) its velocity (m/s)
        dt = np.arange(LASERS) * (FIRING_NS * 1e-9)
        origin = (o_col[:, None, :] + dt[None, :, None] * do_col[:, None, :]).reshape(-1, 3)
        Rmid = (Rc + (0.5 * dt[-1]) * dRc) @ np.kron(np.eye(3), self.R_bl)  # R_site_lidar
        d = np.empty((n_col, LASERS, 3))
        for i in range(3):  # the batched 3x3 products, written out (einsum is slow at this)
            d[..., i] = (Rmid[:, 3 * i, None] * xl + Rmid[:, 3 * i + 1, None] * yl
                         + Rmid[:, 3 * i + 2, None] * se)
        d = d.reshape(-1, 3)
        hits = self.caster.cast(origin, d, per_column=LASERS)

        shape = (len(k), nfb, CHANNELS_PER_BLOCK)
        u = self.rng.random((2, len(hits.t)))
        if p.return_mode == "last":
            dist, refl = self._measure(*self._returns(hits, u, last=True))
        elif dual:
            r_s, f_s = self._returns(hits, u, last=False)
            r_l, f_l = self._returns(hits, u, last=True)
            dist_s, refl_s = self._measure(r_s, f_s)
            same = (r_l == r_s) | ~np.isfinite(r_l)
            dist_l, refl_l = self._measure(r_l, f_l)
            dist_l = np.where(same, dist_s, dist_l)  # one echo: both blocks carry it
            refl_l = np.where(same, refl_s, refl_l)
            # blocks in pairs: the last return in the even block, the strongest in the odd one
            dist = np.stack([dist_l.reshape(shape), dist_s.reshape(shape)], axis=2)
            refl = np.stack([refl_l.reshape(shape), refl_s.reshape(shape)], axis=2)
        else:
            dist, refl = self._measure(*self._returns(hits, u, last=False))
        shape = (len(k), BLOCKS_PER_PACKET, CHANNELS_PER_BLOCK)
        block_az = (self.az0_deg + fire[:, :, 0].astype(np.float64) * self.deg_per_ns) % 360.0
        if dual:
            block_az = np.repeat(block_az, 2, axis=1)
        az_cdeg = np.round(block_az * 100.0).astype(np.int64) % 36000
        sensor_ns = self.start_ns + k * self.packet_ns
        stamp_us = ((sensor_ns // 1000) % HOUR_US).astype(np.uint32)
        raw = encode_data_packets(
            az_cdeg.astype(np.uint16), dist.reshape(shape), refl.reshape(shape), stamp_us,
            return_mode=RETURN_MODES[p.return_mode],
        )
        host = self._host_times(sensor_ns + self.packet_ns)
        return [
            LidarPacket(host_ns=int(h), sensor_ns=int(s), data=row.tobytes())
            for h, s, row in zip(host, sensor_ns, raw, strict=True)
        ]

    def _returns(self, hits, u: np.ndarray, *, last: bool) -> tuple[np.ndarray, np.ndarray]:
        """True range (m, inf = none) and reflectivity of each beam's reported echo: the
        strongest, or the last (the surface behind a stem edge, the solid surface behind
        foliage the beam partly passes). ``u`` (2, N) uniform draws shared by both echoes of a
        beam: foliage pass-through and foliage reflectivity."""
        p = self.params
        r = hits.t.copy()
        refl = hits.reflectivity * (0.45 + 0.55 * hits.cos_inc)
        if p.mixed_pixels:
            r, refl = self._mix(r, refl, hits, last=last)
        shrub = hits.kind == KIND_SHRUB
        if last:
            through = shrub & np.isfinite(hits.solid_t) & (u[0] < 0.6)
            r = np.where(through, hits.solid_t, r)
            refl = np.where(through, hits.solid_refl * 0.7, refl)
            shrub &= ~through
        refl = np.where(shrub, refl * (0.4 + 0.8 * u[1]), refl)
        return r, refl

    def _measure(self, r: np.ndarray, refl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Detection, dropouts, range noise and 2 mm quantisation: raw distances (uint16, 0 =
        no return) and reflectivities (uint8)."""
        p = self.params
        n = len(r)
        valid = np.isfinite(r)
        # detection: weak returns fade out towards the maximum range
        reach = p.max_range_m * np.sqrt(np.clip(refl, 1.0, 100.0) / 60.0)
        valid &= r < np.minimum(reach, p.max_range_m)
        valid &= self.rng.random(n) >= p.dropout_prob
        r_noisy = r + self.rng.normal(0.0, p.range_sigma_m, n)
        valid &= r_noisy > p.min_range_m
        dist = np.where(valid, np.round(np.where(valid, r_noisy, 0.0) / _DIST_UNIT_M), 0)
        dist = np.clip(dist, 0, 0xFFFF).astype(np.uint16)
        refl_q = np.clip(np.round(refl + self.rng.normal(0.0, 2.0, n)), 1, 100)
        return dist, np.where(dist > 0, refl_q, 0).astype(np.uint8)

    def _mix(self, r: np.ndarray, refl: np.ndarray, hits, *, last: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
        """Mixed pixels: a footprint split between a stem edge and the surface behind. Within
        ``mix_window_m`` the two echoes merge into one at the energy-weighted mean range;
        farther apart they are separate echoes: the stronger one, or the farther for the last
        return."""
        p = self.params
        e = np.isfinite(hits.edge_t)
        if not e.any():
            return r, refl
        f = hits.edge_frac[e]
        ts, tb = hits.edge_t[e], hits.back_t[e]
        es = f * hits.edge_refl[e] / np.maximum(ts, 1.0) ** 2
        has_back = np.isfinite(tb)
        tb_safe = np.where(has_back, tb, ts)
        eb = np.where(has_back, (1 - f) * hits.back_refl[e] / np.maximum(tb_safe, 1.0) ** 2, 0.0)
        close = has_back & (np.abs(tb_safe - ts) < p.mix_window_m)
        mixed = (es * ts + eb * tb_safe) / np.maximum(es + eb, 1e-12)
        pick_edge = (es >= eb) if not last else ~has_back
        chosen = np.where(pick_edge, ts, tb_safe)
        r_new = np.where(close, mixed, chosen)
        refl_new = np.where(close, f * hits.edge_refl[e] + (1 - f) * hits.back_refl[e],
                            np.where(pick_edge, hits.edge_refl[e], hits.back_refl[e]))
        r = r.copy()
        refl = refl.copy()
        r[e] = r_new
        refl[e] = refl_new
        return r, refl

    def _host_times(self, ready_ns: np.ndarray) -> np.ndarray:
        lo, hi = self.params.latency_ms
        lat = lo * 1e6 + self.rng.exponential((hi - lo) * 1e6 / 4, len(ready_ns))
        host = ready_ns + np.minimum(lat, hi * 1e6).astype(np.int64)
        host = np.maximum(host, self._last_host + 1)
        ramp = np.arange(len(host), dtype=np.int64)
        host = np.maximum.accumulate(host - ramp) + ramp  # strictly increasing
        self._last_host = int(host[-1]) if len(host) else self._last_host
        return host

    def position_packets(self, t0_ns: int, t1_ns: int) -> list[LidarPacket]:
        """Position packets (port 8308) at each whole UTC second in [t0, t1) after the start."""
        out = []
        first = -(-(self.start_ns + int(t0_ns)) // 1_000_000_000)
        last = self.start_ns + int(t1_ns)
        for sec in range(first, -(-last // 1_000_000_000)):
            t_ns = sec * 1_000_000_000
            if t_ns >= last:
                break
            nmea = self.rmc_at(t_ns) if self.rmc_at else b""
            stamp = (t_ns // 1000) % HOUR_US
            data = encode_position_packet(stamp, nmea + b"\r\n" if nmea else b"", pps_status=2)
            host = t_ns + 300_000 + int(self.rng.integers(0, 500_000))
            out.append(LidarPacket(host_ns=host, sensor_ns=t_ns, data=data,
                                   port=VELODYNE_POSITION_PORT))
        return out


__all__ = ["LidarParams", "LidarSimulator"]
