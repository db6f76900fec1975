"""The vectorised decoder against velodyne_decoder, per-point timing, and bad packets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.messages import LidarPacket
from drivers.velodyne import (
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    PointCloud,
    VelodyneDecoder,
    table_for,
)
from drivers.velodyne.synthetic import synthetic_packets

TESTDATA = Path(__file__).resolve().parents[2] / "shared" / "testdata"
REAL_PACKET = TESTDATA / "vlp16_real_packet.bin"
HOST_HOUR_NS = 1_781_002_800_000_000_000  # a top of the hour, UTC ns

try:
    import velodyne_decoder as vd
except ImportError:  # the reference is a test extra; the other tests run without it
    vd = None
needs_reference = pytest.mark.skipif(
    vd is None, reason="velodyne_decoder (the reference decoder, test extra) is not installed"
)


def _packets(raw: np.ndarray, stamps_us: np.ndarray) -> list[LidarPacket]:
    return [
        LidarPacket(
            host_ns=HOST_HOUR_NS + int(s) * 1000,
            sensor_ns=HOST_HOUR_NS + int(s) * 1000,
            data=raw[i].tobytes(),
        )
        for i, s in enumerate(stamps_us)
    ]


def _reference(model: str, packets: list[LidarPacket]) -> tuple[np.ndarray, np.ndarray]:
    """velodyne_decoder's points (N, 8) and their absolute times (ns, float64)."""
    models = {"VLP-16": vd.Model.VLP16, "VLP-32C": vd.Model.VLP32C, "HDL-32E": vd.Model.HDL32E}
    decoder = vd.ScanDecoder(vd.Config(model=models[model], min_range=0.4, max_range=130.0))
    stamps = [(p.sensor_ns - HOST_HOUR_NS) * 1e-9 for p in packets]
    pairs = zip(stamps, packets, strict=True)
    vector = vd.PacketVector([vd.VelodynePacket(s, p.data) for s, p in pairs])
    stamp, points = decoder.decode(vector)
    t_ns = HOST_HOUR_NS + (stamp.device + points[:, 4].astype(np.float64)) * 1e9
    return points, t_ns


def _assert_matches(model: str, ours: PointCloud, packets: list[LidarPacket], dual: bool) -> None:
    ref, ref_t = _reference(model, packets)
    assert len(ours) == len(ref) > 0
    # velodyne_decoder return types: 1 strongest, 2 last, 3 both (one point)
    ref_ret = (ref[:, 7] == 2).astype(int) if dual else np.zeros(len(ref), int)
    ref_ring = ref[:, 6].astype(int)
    order_ours = np.lexsort((ours.t_ns, ours.return_index, ours.ring))
    order_ref = np.lexsort((ref_t, ref_ret, ref_ring))
    np.testing.assert_array_equal(ours.ring[order_ours], ref_ring[order_ref])
    np.testing.assert_array_equal(ours.return_index[order_ours], ref_ret[order_ref])
    dt = np.abs(ours.t_ns[order_ours] - ref_t[order_ref])
    assert dt.max() < 500  # ns: same firing (firings are >= 1152 ns apart)
    np.testing.assert_array_equal(ours.intensity[order_ours], ref[order_ref, 3].astype(np.uint8))
    error = np.linalg.norm(ours.xyz[order_ours] - ref[order_ref, :3], axis=1)
    assert np.mean(error <= 1e-3) >= 0.999
    assert np.all(error <= 0.05)


@needs_reference
@pytest.mark.skipif(not REAL_PACKET.is_file(), reason=f"real packet not found at {REAL_PACKET}")
def test_real_vlp16_packet_equals_velodyne_decoder() -> None:
    data = REAL_PACKET.read_bytes()
    stamp_us = int.from_bytes(data[1200:1204], "little")
    packets = [LidarPacket(HOST_HOUR_NS + stamp_us * 1000, HOST_HOUR_NS + stamp_us * 1000, data)]
    decoder = VelodyneDecoder("VLP-16")
    cloud = decoder.decode(packets)
    _assert_matches("VLP-16", cloud, packets, dual=False)
    assert decoder.counters.product_mismatch == 0 and decoder.counters.points == len(cloud)
    # the azimuth wraps from 359.x to 0.x inside this packet
    assert cloud.azimuth_deg.max() > 359.0 and cloud.azimuth_deg.min() < 1.0


@needs_reference
@pytest.mark.parametrize("model", ["VLP-16", "VLP-32C", "HDL-32E"])
@pytest.mark.parametrize("mode", [RETURN_STRONGEST, RETURN_LAST, RETURN_DUAL])
def test_synthetic_packets_equal_velodyne_decoder(model: str, mode: int) -> None:
    raw, stamps = synthetic_packets(150, model=model, return_mode=mode, seed=mode)
    packets = _packets(raw, stamps)
    decoder = VelodyneDecoder(model)
    cloud = decoder.decode(packets)
    _assert_matches(model, cloud, packets, dual=mode == RETURN_DUAL)
    assert decoder.counters.decoded == 150 and decoder.counters.bad_flag == 0


def test_per_point_time_follows_the_vlp16_firing_sequence() -> None:
    raw, stamps = synthetic_packets(2, empty_fraction=0.0, seed=5)
    packets = _packets(raw, stamps)
    cloud = VelodyneDecoder("VLP-16", min_range_m=0.0, max_range_m=1000.0).decode(packets)
    # keep packet 0; points come out in packet, block, channel order
    t = cloud.t_ns[:384].reshape(12, 2, 16) - packets[0].sensor_ns
    firing = np.arange(16) * 2304
    for block in range(12):
        np.testing.assert_array_equal(t[block, 0], block * 110_592 + firing)
        np.testing.assert_array_equal(t[block, 1], block * 110_592 + 55_296 + firing)
    assert cloud.t_ns.dtype == np.int64


def test_dual_return_pairs_share_firing_time() -> None:
    raw, stamps = synthetic_packets(1, return_mode=RETURN_DUAL, empty_fraction=0.0, seed=2)
    cloud = VelodyneDecoder("VLP-16", min_range_m=0.0, max_range_m=1000.0).decode(
        _packets(raw, stamps)
    )
    assert set(np.unique(cloud.return_index)) == {0, 1}
    offsets = np.unique(cloud.t_ns - cloud.t_ns.min())
    assert offsets.max() == 5 * 110_592 + 55_296 + 15 * 2304  # six firing pairs


def test_range_limits_drop_points() -> None:
    raw, stamps = synthetic_packets(20, seed=9)
    packets = _packets(raw, stamps)
    near = VelodyneDecoder("VLP-16", min_range_m=1.0, max_range_m=20.0).decode(packets)
    r = np.sqrt(near.x**2 + near.y**2 + near.z**2)
    assert len(near) > 0 and r.min() > 0.95 and r.max() < 20.05
    assert len(near) < len(VelodyneDecoder("VLP-16").decode(packets))


def test_bad_packets_cost_only_themselves() -> None:
    raw, stamps = synthetic_packets(6, seed=4)
    packets = _packets(raw, stamps)
    good = VelodyneDecoder("VLP-16").decode(packets)
    broken_flag = bytearray(packets[2].data)
    broken_flag[500] ^= 0xFF  # block 5 flag byte
    mismatched = bytearray(packets[3].data)
    mismatched[1205] = 0x21  # early VLP-16 firmware reports the HDL-32E id
    damaged = [
        packets[0],
        LidarPacket(1, 1, packets[1].data[:1000]),
        LidarPacket(1, 1, bytes(512), port=8308),
        LidarPacket(1, 1, bytes(broken_flag)),
        LidarPacket(packets[3].host_ns, packets[3].sensor_ns, bytes(mismatched)),
        packets[4],
        packets[5],
    ]
    decoder = VelodyneDecoder("VLP-16")
    cloud = decoder.decode(damaged)
    counters = decoder.counters
    assert counters.bad_length == 1 and counters.bad_flag == 1 and counters.product_mismatch == 1
    assert counters.packets == 7 and counters.decoded == 4 and counters.position_packets == 1
    # the survivors decode exactly as they do alone, the mismatched one as configured
    alone = VelodyneDecoder("VLP-16").decode([packets[i] for i in (0, 3, 4, 5)])
    np.testing.assert_array_equal(cloud.x, alone.x)
    np.testing.assert_array_equal(cloud.t_ns, alone.t_ns)
    assert len(cloud) < len(good)


def test_large_batches_equal_small_ones() -> None:
    raw, stamps = synthetic_packets(600, seed=8)
    packets = _packets(raw, stamps)
    whole = VelodyneDecoder("VLP-16").decode(packets)
    parts = PointCloud.concatenate(
        [VelodyneDecoder("VLP-16").decode(packets[i : i + 75]) for i in range(0, 600, 75)]
    )
    np.testing.assert_array_equal(whole.t_ns, parts.t_ns)
    np.testing.assert_array_equal(whole.y, parts.y)


def test_custom_table_overrides_the_model_table() -> None:
    import dataclasses

    table = dataclasses.replace(table_for("VLP-16"), vert_offset_m=np.zeros(16))
    raw, stamps = synthetic_packets(3, seed=1)
    packets = _packets(raw, stamps)
    default = VelodyneDecoder("VLP-16").decode(packets)
    flat = VelodyneDecoder(table=table).decode(packets)
    np.testing.assert_array_equal(default.x, flat.x)
    assert np.abs(default.z - flat.z).max() == pytest.approx(0.01123, abs=1e-4)
