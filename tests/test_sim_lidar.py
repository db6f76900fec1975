"""Simulated VLP-16: real packets that velodyne_decoder decodes onto the simulated surfaces.

The packets are read back from the recording through ``edge.recording.replay.iter_raw``, decoded
by the reference decoder, put into the site frame with the true pose at each point's time, and
compared with the true scene.
"""

from __future__ import annotations

import numpy as np
import pytest
import velodyne_decoder as vd
from pynmeagps import NMEAReader

from drivers.messages import VELODYNE_DATA_PORT, VELODYNE_POSITION_PORT, LidarPacket
from drivers.velodyne.calibration import PACKET_SIZE, POSITION_PACKET_SIZE
from edge.recording.replay import iter_raw
from edge.rig import parse_rig
from edge.sim.lidar import PACKET_NS, LidarParams, LidarSimulator
from edge.sim.rigdefaults import DEFAULT_RIG_TOML
from edge.sim.run import DEFAULT_START_NS, SimConfig, simulate
from edge.sim.scene import make_scene
from edge.sim.seeding import generator
from edge.sim.surfaces import distance_to_surfaces
from edge.sim.trajectory import Trajectory

SEED = 3
SECONDS = 2.5
RIG = parse_rig(DEFAULT_RIG_TOML)
SIGMA = RIG.lidar.effective_range_sigma_m


@pytest.fixture(scope="module")
def packets(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim_lidar")
    simulate(out, SimConfig(seed=SEED, seconds=SECONDS, camera=False, imu=False))
    return [m for m in iter_raw(out / "recording.mcap") if isinstance(m, LidarPacket)]


def _site_points(pkts, traj: Trajectory) -> np.ndarray:
    """Decode with velodyne_decoder and move each point into the site frame at its own time."""
    dec = vd.StreamDecoder(vd.Config(model=vd.Model.VLP16))
    out = []
    scans = [dec.decode(p.host_ns * 1e-9, p.data) for p in pkts]
    scans = [s for s in [*scans, dec.finish()] if s is not None]
    for stamp, pts in scans:
        t = stamp.device + pts[:, 4].astype(np.float64) - DEFAULT_START_NS * 1e-9
        ps = traj.sample(t)
        R = ps.R @ RIG.lidar.rotation()
        o = ps.p + ps.R @ np.asarray(RIG.lidar.xyz)
        out.append(o + np.einsum("nij,nj->ni", R, pts[:, :3].astype(np.float64)))
    return np.vstack(out)


def test_decoded_points_lie_on_the_simulated_surfaces(packets):
    scene = make_scene(SEED)
    traj = Trajectory(scene, 0, SECONDS, generator(SEED, "trajectory", 0))
    data = [p for p in packets if p.port == VELODYNE_DATA_PORT]
    pts = _site_points(data, traj)
    assert len(pts) > 0.4 * len(data) * 384  # most beams return something
    dist, kind = distance_to_surfaces(scene, pts[::2])  # every other point: plenty, and fast
    assert np.median(dist) <= SIGMA
    stem = kind == 2
    assert stem.sum() > 500  # the stems are seen
    assert np.median(dist[stem]) <= SIGMA
    assert np.mean(kind == 1) > 0.5  # mostly ground, as in a real forest scan


def test_packets_have_the_vlp16_layout_rate_and_stamps(packets):
    data = [p for p in packets if p.port == VELODYNE_DATA_PORT]
    assert len(data) == -(-int(SECONDS * 1e9) // PACKET_NS)  # one per 1.327104 ms
    raw = np.frombuffer(b"".join(p.data for p in data), np.uint8).reshape(-1, PACKET_SIZE)
    blocks = raw[:, :1200].reshape(-1, 12, 100)
    assert np.all(blocks[:, :, 0] == 0xFF) and np.all(blocks[:, :, 1] == 0xEE)
    assert np.all(raw[:, 1204] == 0x37) and np.all(raw[:, 1205] == 0x22)
    az = blocks[:, :, 2].astype(np.int64) | (blocks[:, :, 3].astype(np.int64) << 8)
    assert az.max() < 36000
    step = np.diff(az.ravel()) % 36000
    assert np.all(np.abs(step - 39.8) <= 1.5)  # 600 rpm: 0.398 deg per 110.592 us block
    stamp = raw[:, 1200:1204].copy().view("<u4").ravel()
    sensor = np.array([p.sensor_ns for p in data])
    np.testing.assert_array_equal(stamp, (sensor // 1000) % 3_600_000_000)
    host = np.array([p.host_ns for p in data])
    assert np.all(np.diff(host) > 0)
    assert np.all((host - sensor > PACKET_NS) & (host - sensor < PACKET_NS + 3_000_000))


def test_position_packets_carry_gprmc_once_a_second(packets):
    pos = [p for p in packets if p.port == VELODYNE_POSITION_PORT]
    assert len(pos) == int(np.ceil(SECONDS))
    for i, p in enumerate(pos):
        assert len(p.data) == POSITION_PACKET_SIZE
        assert p.sensor_ns == DEFAULT_START_NS + i * 10**9
        nmea = p.data[206:].split(b"\0", 1)[0]
        msg = NMEAReader.parse(nmea, validate=1)
        assert msg.msgID == "RMC" and msg.talker == "GP"
        assert msg.time.second == i
        assert p.data[202] == 2  # PPS locked
        assert int.from_bytes(p.data[198:202], "little") == (p.sensor_ns // 1000) % 3_600_000_000


def _sweep(mixed: bool) -> tuple[np.ndarray, np.ndarray]:
    scene = make_scene(SEED)
    traj = Trajectory(scene, 0, 12.0, generator(SEED, "trajectory", 0))
    sim = LidarSimulator(scene, traj, RIG.lidar.rotation(), np.asarray(RIG.lidar.xyz),
                         DEFAULT_START_NS, generator(SEED, "lidar", 0),
                         LidarParams(mixed_pixels=mixed, range_sigma_m=0.005, dropout_prob=0.0))
    pkts = sim.data_packets(10 * 10**9, 10 * 10**9 + 200_000_000)
    pts = _site_points(pkts, traj)
    return distance_to_surfaces(scene, pts)


def test_mixed_pixels_lie_between_stem_edges_and_background():
    d_on, _ = _sweep(True)
    d_off, _ = _sweep(False)
    far_on = np.mean(d_on > 0.03)
    far_off = np.mean(d_off > 0.03)  # 6 sigma of the range noise used here
    assert far_off < 0.002  # without mixing, the points are on the surfaces
    assert far_on > far_off + 0.003  # with mixing, some float between stem edge and background


@pytest.mark.parametrize(("mode", "byte"), [("last", 0x38), ("dual", 0x39)])
def test_last_and_dual_return_modes(mode, byte):
    scene = make_scene(SEED)
    traj = Trajectory(scene, 0, 12.0, generator(SEED, "trajectory", 0))
    sim = LidarSimulator(scene, traj, RIG.lidar.rotation(), np.asarray(RIG.lidar.xyz),
                         DEFAULT_START_NS, generator(SEED, "lidar", 0),
                         LidarParams(return_mode=mode))
    pkts = sim.data_packets(10 * 10**9, 10 * 10**9 + 100_000_000)
    raw = np.frombuffer(b"".join(p.data for p in pkts), np.uint8).reshape(-1, PACKET_SIZE)
    assert np.all(raw[:, 1204] == byte)
    az = raw[:, :1200].reshape(-1, 12, 100)[:, :, 2:4].copy().view("<u2")[..., 0]
    rate = len(pkts) / 0.1
    if mode == "dual":
        assert np.all(az[:, 0::2] == az[:, 1::2])  # block pairs: last, strongest
        assert rate == pytest.approx(2 * 1e9 / PACKET_NS, rel=0.01)
    else:
        assert rate == pytest.approx(1e9 / PACKET_NS, rel=0.01)
    pts = _site_points(pkts, traj)
    dist, _ = distance_to_surfaces(scene, pts)
    assert np.median(dist) <= SIGMA


def test_a_tilted_rotated_mount_still_lands_on_the_surfaces():
    """The rig's LiDAR rotation is applied as CONTRACT says (p_base = R p_lidar + xyz)."""
    rig = parse_rig(DEFAULT_RIG_TOML.replace("rpy_deg = [0.0, 0.0, 0.0]\nrange_sigma_m",
                                             "rpy_deg = [3.0, -8.0, 90.0]\nrange_sigma_m"))
    assert rig.lidar.rpy_deg == (3.0, -8.0, 90.0)
    scene = make_scene(SEED)
    traj = Trajectory(scene, 0, 12.0, generator(SEED, "trajectory", 0))
    sim = LidarSimulator(scene, traj, rig.lidar.rotation(), np.asarray(rig.lidar.xyz),
                         DEFAULT_START_NS, generator(SEED, "lidar", 0))
    pkts = sim.data_packets(10 * 10**9, 10 * 10**9 + 100_000_000)
    dec = vd.StreamDecoder(vd.Config(model=vd.Model.VLP16))
    scans = [s for s in [*(dec.decode(p.host_ns * 1e-9, p.data) for p in pkts), dec.finish()]
             if s is not None]
    good, wrong = [], []
    for stamp, pts in scans:
        t = stamp.device + pts[:, 4].astype(np.float64) - DEFAULT_START_NS * 1e-9
        ps = traj.sample(t)
        o = ps.p + ps.R @ np.asarray(rig.lidar.xyz)
        for R_bl, out in ((rig.lidar.rotation(), good), (RIG.lidar.rotation(), wrong)):
            out.append(o + np.einsum("nij,nj->ni", ps.R @ R_bl, pts[:, :3].astype(np.float64)))
    d_good, _ = distance_to_surfaces(scene, np.vstack(good))
    d_wrong, _ = distance_to_surfaces(scene, np.vstack(wrong))
    assert np.median(d_good) <= SIGMA
    assert np.median(d_wrong) > 3 * np.median(d_good)  # the mount matters: the test can fail
