"""The fast paths of the replay give exactly what the straightforward code gives: the direct CDR
decoder and encoder vs mcap_ros2's dynamic ones, the chunk parser vs mcap's, the vectorised
ground map vs a per-cell reference, the deskew's shared pose query vs ``PoseTrack.at``, and the
window stage in a worker process, or in parts here and there, vs in-process (the whole pipeline,
byte-identical inventory and counters)."""

from __future__ import annotations

import dataclasses
import json
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from rawstreams import mixed_stream

from drivers.messages import LidarPacket, NmeaSentence, XbusMessage
from edge.config import RecordingConfig
from edge.errors import RecordingError
from edge.measure.config import MeasureConfig
from edge.perception.association import AssociationConfig
from edge.perception.ground import GroundConfig, GroundMap
from edge.perception.lidar_stems import LidarStemConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of, run_replay
from edge.pipeline.window_pool import WindowPool, WindowWorkerError
from edge.pipeline.window_stage import WindowJob, WindowSettings, merge_parts, run_window
from edge.pose import PoseTrack, lidar_to_site
from edge.pose.deskew import deskew
from edge.recording import Recorder, fastcdr, layout
from edge.recording import schemas as s
from edge.recording.reader import RecordingReader
from edge.recording.replay import iter_raw
from edge.rig import GnssRig, Mount
from edge.sim.run import SimConfig, simulate

RIG = '[lidar]\nmodel = "VLP-16"\nxyz = [0.25, 0.0, 1.05]\nrpy_deg = [0.0, 0.0, 0.0]\n'


# -- direct CDR decoding ----------------------------------------------------------------------


def _dynamic(schema_name: str):
    """mcap_ros2's dynamic decoder of one of our schemas (what the replay used before)."""
    return generate_dynamic(schema_name, s.DEFINITIONS[schema_name])[schema_name]


def _roundtrip_cases():
    t = 1_780_000_000_123_456_789
    return [
        LidarPacket(t, t - 300_000, bytes(range(256)) * 4 + bytes(182)),
        LidarPacket(t + 1, -5_000_000_001, b"\x01\x02position", 8308),
        LidarPacket(t + 2, t, b"", 8308),
        NmeaSentence(t + 3, t - 1, b"$GNGGA,090000.00,6150.8,N,02417.6,E,4,12,0.7,160.0,M*5A"),
        NmeaSentence(t + 4, t, bytes([0x24, 0xE4, 0xF6, 0xFF, 0x2A])),  # Latin-1 bytes
        NmeaSentence(t + 5, t, b""),
        XbusMessage(t + 6, t - 1000, b"\xfa\xff\x36\x03abc\x11"),
        XbusMessage(t + 7, t, b""),
    ]


def _cdr(name: str, ros: dict) -> bytes:
    """mcap_ros2's dynamic CDR encoding (what the Recorder wrote before edge.recording.fastcdr's
    encoders)."""
    return serialize_dynamic(name, s.DEFINITIONS[name])[name](ros)


@pytest.mark.parametrize("msg", _roundtrip_cases(), ids=lambda m: type(m).__name__)
def test_the_direct_encoder_writes_what_the_dynamic_one_writes(msg) -> None:
    (topic, ros), = layout.to_ros(msg)
    name = layout.TOPIC_SCHEMAS[topic]
    assert fastcdr.ENCODERS[name](ros) == _cdr(name, ros)


def test_the_direct_encoder_fails_where_the_dynamic_one_fails() -> None:
    beyond_2038 = (1 << 31) * 1_000_000_000  # the stamp's int32 seconds overflow
    for msg in (LidarPacket(0, beyond_2038, bytes(1206)), NmeaSentence(0, beyond_2038, b"$GP"),
                XbusMessage(0, beyond_2038, b"\xfa"), LidarPacket(0, 0, b"x", 70000)):
        (topic, ros), = layout.to_ros(msg)
        name = layout.TOPIC_SCHEMAS[topic]
        with pytest.raises(struct.error):
            _cdr(name, ros)
        with pytest.raises(struct.error):
            fastcdr.ENCODERS[name](ros)


@pytest.mark.parametrize("msg", _roundtrip_cases(), ids=lambda m: type(m).__name__)
def test_the_direct_decoder_gives_what_the_dynamic_one_gives(msg) -> None:
    (topic, ros), = layout.to_ros(msg)
    name = layout.TOPIC_SCHEMAS[topic]
    data = _cdr(name, ros)
    fast = fastcdr.decoder_for(name, "ros2msg", s.DEFINITIONS[name].encode(), "cdr")
    assert fast is not None
    expected = layout.from_ros(name, _dynamic(name)(data), 42, layout.CameraState())
    assert fast(data, 42) == expected == [dataclasses.replace(msg, host_ns=42)]


def test_the_direct_decoder_fails_where_the_dynamic_one_fails() -> None:
    name = s.NMEA_SENTENCE
    good = _cdr(name, {"header": layout._header(5, "gnss"), "sentence": "$GPGGA"})
    fast = fastcdr.DECODERS[name]
    not_utf8 = good.replace(b"$GPGGA", b"$\xff\xfeGGA")
    for data in (good[:3], good[:14], not_utf8):
        with pytest.raises(Exception):  # noqa: B017 - whatever the dynamic decoder raises
            layout.from_ros(name, _dynamic(name)(data), 0, layout.CameraState())
        with pytest.raises(Exception):  # noqa: B017
            fast(data, 0)
    # a Velodyne packet cut short: both give the shorter payload
    velo = _cdr(s.VELODYNE_PACKET, {"stamp": layout.stamp(7), "data": bytes(1206)})[:500]
    dyn = layout.from_ros(s.VELODYNE_PACKET, _dynamic(s.VELODYNE_PACKET)(velo), 0,
                          layout.CameraState())
    assert fastcdr.DECODERS[s.VELODYNE_PACKET](velo, 0) == dyn
    # big-endian CDR (never written by edge) is left to the dynamic decoder
    assert fast(b"\x00\x00" + good[2:], 0) is None


def test_only_our_own_schemas_byte_for_byte_get_the_direct_decoder() -> None:
    name = s.XBUS_FRAME
    ours = s.DEFINITIONS[name].encode()
    assert fastcdr.decoder_for(name, "ros2msg", ours, "cdr") is fastcdr.xbus_frame
    assert fastcdr.decoder_for(name, "ros2msg", ours + b"\nuint8 extra\n", "cdr") is None
    assert fastcdr.decoder_for(name, "ros2msg", ours, "json") is None
    assert fastcdr.decoder_for(s.COMPRESSED_IMAGE, "ros2msg",
                               s.DEFINITIONS[s.COMPRESSED_IMAGE].encode(), "cdr") is None


# -- chunk parsing ------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_chunk_parser_reads_what_mcap_reads(tmp_path: Path, compression: str) -> None:
    from edge.pipeline.config import EdgeConfig

    path = tmp_path / "rec.mcap"
    config = RecordingConfig(compression=compression)
    with Recorder(path, rig_toml=RIG, config_toml=EdgeConfig().to_toml(), config=config) as rec:
        for m in mixed_stream(seconds=1.5, seed=5):
            rec.push(m)
    with RecordingReader(path) as reader:
        ours = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for c, m in reader.messages()]
        assert reader.damage == []
    with open(path, "rb") as f:
        theirs = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                  for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert len(ours) > 1000 and ours == theirs


def test_a_chunk_record_past_the_chunk_end_is_an_error() -> None:
    from mcap.records import Chunk

    from edge.recording.reader import _chunk_records

    body = bytes([0x05]) + (100).to_bytes(8, "little") + bytes(30)
    chunk = Chunk(compression="", data=body, message_end_time=0, message_start_time=0,
                  uncompressed_crc=0, uncompressed_size=len(body))
    with pytest.raises(RecordingError):
        _chunk_records(chunk)


# -- ground map ---------------------------------------------------------------------------------


class _ReferenceGround:
    """The per-cell ground map the vectorised one implements (dict of sample lists): per scan
    and cell the lower median of the points within layer_m of the lowest; a cell's value the
    sample_quantile of its samples, capped at max_step_m above the lowest mean of two opposite
    neighbours' values."""

    def __init__(self, c: GroundConfig) -> None:
        self.c, self.samples = c, {}

    def add_scan(self, xyz: np.ndarray) -> None:
        ij = np.floor(xyz[:, :2] / self.c.cell_m).astype(np.int64)
        for cell in {tuple(v) for v in ij.tolist()}:
            z = np.sort(xyz[(ij[:, 0] == cell[0]) & (ij[:, 1] == cell[1]), 2])
            if len(z) >= self.c.min_points:
                layer = z[z <= z[0] + self.c.layer_m]
                lst = self.samples.setdefault(cell, [])
                lst.append(float(layer[(len(layer) - 1) // 2]))
                del lst[: -self.c.max_samples]

    def low(self, i: int, j: int) -> float | None:
        lst = self.samples.get((i, j))
        if lst is None:
            return None
        return sorted(lst)[int((len(lst) - 1) * self.c.sample_quantile)]

    def cell(self, i: int, j: int) -> float | None:
        own = self.low(i, j)
        if own is None:
            return None
        pairs = [(self.low(i + di, j + dj), self.low(i - di, j - dj))
                 for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1))]
        means = [0.5 * (a + b) for a, b in pairs if a is not None and b is not None]
        return min([own] + [m + self.c.max_step_m for m in means])

    def heights(self, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        c = self.c
        out = np.full(len(east), np.nan)
        for k, (e, n) in enumerate(zip(east, north, strict=True)):
            u, v = e / c.cell_m - 0.5, n / c.cell_m - 0.5
            i0, j0 = int(np.floor(u)), int(np.floor(v))
            fu, fv = u - i0, v - j0
            total = weight = 0.0
            for di, dj, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                              (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
                h = self.cell(i0 + di, j0 + dj)
                if h is not None:
                    total += w * h
                    weight += w
            if weight > 1e-6:
                out[k] = total / weight
            else:  # the wider search around the cell
                ci, cj = i0 + 1, j0 + 1
                for radius in range(c.search_cells + 1):
                    found = [(np.hypot((i + 0.5) * c.cell_m - ci * c.cell_m,
                                       (j + 0.5) * c.cell_m - cj * c.cell_m), h)
                             for i in range(ci - radius, ci + radius + 1)
                             for j in range(cj - radius, cj + radius + 1)
                             if (h := self.cell(i, j)) is not None]
                    if found:
                        d, h = np.array(found).T
                        w = 1.0 / (d + 0.25 * c.cell_m)
                        out[k] = float(np.sum(w * h) / np.sum(w))
                        break
        return out


@pytest.mark.parametrize("spread_m", [12.0, 400.0])  # 400 m: the sort fallbacks (large boxes)
def test_the_ground_map_matches_the_per_cell_reference(spread_m: float) -> None:
    rng = np.random.default_rng(11)
    config = GroundConfig(max_samples=4)  # ring buffers wrap
    ours, ref = GroundMap(config), _ReferenceGround(config)
    for k in range(9):
        n = 3000
        centre = rng.uniform(-5, 5, 2) + k
        xy = centre + np.concatenate([rng.normal(0, 3, (n - 300, 2)),
                                      rng.normal(0, spread_m / 4, (300, 2))])
        z = 0.05 * xy[:, 0] + rng.exponential(0.3, n)
        z[rng.random(n) < 0.2] = np.round(z[rng.random(n) < 0.2][0], 2)  # equal heights
        xyz = np.column_stack([xy, z])
        ours.add_scan(xyz)
        ref.add_scan(xyz)
        q = centre + np.concatenate([rng.normal(0, 6, (400, 2)),  # some far from any data
                                     [[-10 * spread_m] * 2, [10 * spread_m] * 2]])
        got, want = ours.heights(q[:, 0], q[:, 1]), ref.heights(q[:, 0], q[:, 1])
        assert np.array_equal(got, want, equal_nan=True)
        assert np.isnan(got).any() and not np.isnan(got).all()
    assert ours.height(*centre) == pytest.approx(ref.heights(centre[:1], centre[1:])[0], abs=1)


# -- deskew -------------------------------------------------------------------------------------


def _track() -> PoseTrack:
    track = PoseTrack(GnssRig(xyz=(0.0, 0.0, 1.5)))
    for k in range(40):
        t = k * 100_000_000
        track.add_fix(t, (1.5 * k / 10, 0.02 * k, 0.1), np.diag([1e-4, 2e-4]), 0.02)
        track.add_heading(t, 80.0 + k * 0.5)
    return track


def test_the_deskew_pose_at_the_scan_middle_is_that_of_track_at() -> None:
    track, lidar = _track(), Mount(xyz=(0.25, 0.0, 1.05), rpy_deg=(0.5, -1.0, 2.0))
    rng = np.random.default_rng(4)
    t = np.sort(rng.integers(1_000_000_000, 1_100_000_000, 5000))
    xyz = rng.normal(0, 10, (5000, 3))
    mid = (int(t.min()) + int(t.max())) // 2
    site, origin, valid, at_mid = deskew(xyz, t, track, lidar, mid)
    ref = lidar_to_site(xyz, t, track, lidar)
    for a, b in zip((site, origin, valid), ref, strict=True):
        assert np.array_equal(a, b)
    direct = track.at(np.array([mid]))
    assert at_mid is not None
    for name in ("R_site_base", "p_site_base", "cov_en", "heading_sigma_rad", "valid"):
        assert np.array_equal(getattr(at_mid, name), getattr(direct, name)), name
    assert deskew(xyz, t, track, lidar, int(t.max()) + 10**9)[3] is None  # outside: not given


# -- the window stage in a worker process -------------------------------------------------------


def _jobs(n: int) -> list[WindowJob]:
    """Windows of one synthetic stem each (its points from 0.3 m above a flat ground up)."""
    from measure_synth import synth_stem

    rng = np.random.default_rng(8)
    jobs = []
    for kind in ("circle", "ellipse", "lobed") * (n // 3):
        p = synth_stem(rng, kind, range_m=float(rng.uniform(3.0, 6.0)))[0]
        n_points, ground = len(p.xyz), float(np.percentile(p.xyz[:, 2], 1)) - 0.3
        jobs.append(WindowJob(p.t_ns, p.xyz, p.sensor_xyz, np.zeros(n_points, np.int32),
                              np.full(n_points, ground), p.pose_cov_en, p.heading_sigma_rad))
    return jobs


def _settings() -> WindowSettings:
    return WindowSettings(LidarStemConfig(), AssociationConfig(), True, MeasureConfig(), 0.02,
                          0.0015, (0.01, 0.01, 0.01), (0.002, 0.002, 0.003), 1.0)


@pytest.mark.parametrize("start", ["spawn", "fork"])
def test_the_worker_runs_windows_exactly_as_in_process(start) -> None:
    jobs, settings = _jobs(9), _settings()
    with WindowPool(settings, start) as pool:
        assert pool.start_method == start
        futures = [pool.submit(job) for job in jobs]
        got = [f.result(timeout=120) for f in futures]
        bad = dataclasses.replace(jobs[0], xyz=np.zeros((5, 2)))
        with pytest.raises(IndexError):
            pool.submit(bad).result(timeout=120)
        assert pool.submit(jobs[0]).result(timeout=120).counters  # still serving
    want = [run_window(job, settings) for job in jobs]
    assert [_comparable(w) for w in got] == [_comparable(w) for w in want]
    assert sum(type(r).__name__ == "StemObservation" for w in want for r in w.results) >= 3


@pytest.mark.parametrize("start", ["spawn", "fork"])
def test_a_dead_worker_fails_what_is_pending(start) -> None:
    jobs = _jobs(3)
    pool = WindowPool(_settings(), start)
    try:
        assert pool.submit(jobs[0]).result(timeout=120).counters
        pool._proc.kill()
        pool._proc.wait(timeout=30)
        with pytest.raises(WindowWorkerError):
            pool.submit(jobs[1]).result(timeout=30)  # refused, or failed when the reader sees it
    finally:
        pool.close()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    return simulate(out, SimConfig(seed=4, seconds=10.0, camera=False)).recording


def test_a_replay_with_the_worker_is_byte_identical_to_one_in_process(recording, tmp_path):
    reports = {}
    for workers in (0, 1):
        out = tmp_path / f"w{workers}"
        outcome = run_replay(recording, out, progress=False, measure_workers=workers)
        reports[workers] = outcome.report
    a = (tmp_path / "w0" / "inventory.csv").read_bytes()
    b = (tmp_path / "w1" / "inventory.csv").read_bytes()
    assert a == b and a.count(b"\n") > 3
    for key in ("counts", "rejections", "uncertainty_budget", "pipeline"):
        assert json.dumps(reports[0][key]) == json.dumps(reports[1][key]), key
    assert reports[1]["timings_s"]["measure"]["total"] > 0
    assert Counter(reports[1]["pipeline"]["counters"])["observations"] > 0


def _comparable(w) -> str:
    """Every field of a WindowResult, every float, but the seconds (they are timings)."""
    return repr((w.counters, w.rejections, w.results, w.bias_cov))


def test_a_window_measured_in_parts_is_the_window_measured_whole() -> None:
    stems = _jobs(6)  # one stem a job, far apart: one window of six stems
    job = WindowJob(stems[0].t_mid_ns, *(np.concatenate([getattr(j, f) for j in stems])
                                         for f in ("xyz", "sensor_xyz", "sweep", "ground_z")),
                    stems[0].pose_cov_en, stems[0].heading_sigma_rad)
    settings = _settings()
    whole = run_window(job, settings)
    assert len(whole.results) >= 5
    for n in (2, 3, 7):  # 7: more parts than candidates, some parts empty
        parts = [run_window(dataclasses.replace(job, part=(k, n)), settings) for k in range(n)]
        assert [len(p.results) for p in parts] != [len(whole.results)] + [0] * (n - 1)
        assert _comparable(merge_parts(parts)) == _comparable(whole)
        assert merge_parts(parts).seconds["stems"] == parts[0].seconds["stems"]


def _pipeline_replay(recording: Path, **kwargs) -> Pipeline:
    """Every message of ``recording`` pushed into a Pipeline(**kwargs) as fast as it goes."""
    pipeline = Pipeline(rig_of(recording), **kwargs)
    for msg in iter_raw(recording):
        pipeline.push(msg)
    pipeline.finish()
    return pipeline


def test_windows_split_between_this_process_and_the_worker_give_the_same_map(recording):
    inline = _pipeline_replay(recording)
    split = _pipeline_replay(recording, measure_workers=1, split_windows=True)
    # pushed as fast as it goes, every window finds the worker idle: it is measured in parts
    assert split.window_queue.windows_split == split.windows == inline.windows > 10
    assert (split.counters, split.rejections) == (inline.counters, inline.rejections)
    assert repr(split.observations) == repr(inline.observations)
    assert repr(split.tree_map.trees()) == repr(inline.tree_map.trees())
    assert inline.counters["observations"] > 10


def test_a_window_whose_stage_raises_is_skipped_and_counted_the_same_everywhere(
        recording, monkeypatch, caplog):
    """A failing window (here: every window with a candidate of a point count divisible by 5)
    costs that window, counted and logged, whether it ran here, in a worker or in parts."""
    import edge.pipeline.window_queue as queue_module
    import edge.pipeline.window_stage as stage

    def measure_or_fail(points, config):
        if len(points.xyz) % 5 == 0:
            raise FloatingPointError("a candidate this stage cannot measure")
        return real(points, config)

    real = stage.measure_stem
    monkeypatch.setattr(stage, "measure_stem", measure_or_fail)
    # the worker forked, so that it has the failing stage too
    monkeypatch.setattr(queue_module, "WindowPool",
                        lambda settings: WindowPool(settings, start="fork"))

    with caplog.at_level("ERROR", logger="edge.pipeline.window_queue"):
        runs = [_pipeline_replay(recording, **kwargs) for kwargs in
                ({}, {"measure_workers": 1}, {"measure_workers": 1, "split_windows": True})]
    failed = runs[0].counters["windows_failed"]
    assert 0 < failed < runs[0].windows and runs[0].counters["observations"] > 5
    assert sum("window stage failed (FloatingPointError" in r.getMessage()
               for r in caplog.records) >= 3 * failed
    for other in runs[1:]:
        assert (other.counters, other.rejections) == (runs[0].counters, runs[0].rejections)
        assert repr(other.tree_map.trees()) == repr(runs[0].tree_map.trees())


# -- stem finder --------------------------------------------------------------------------------


def test_the_union_find_labels_components_as_scipy_does() -> None:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from edge.components import connected_labels

    rng = np.random.default_rng(3)
    cases = [(1, np.zeros((0, 2), np.int64)), (7, np.zeros((0, 2), np.int64))]
    for _ in range(60):
        n = int(rng.integers(2, 400))
        xy = rng.normal(0, 0.4, (n, 2))  # point clusters, as the finder sees them
        cases.append((n, cKDTree(xy).query_pairs(0.08, output_type="ndarray")))
        p = rng.integers(0, n, (int(rng.integers(1, 300)), 2))  # arbitrary graphs, long chains
        cases.append((n, p[p[:, 0] != p[:, 1]]))
    for n, pairs in cases:
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), (n, n))
        want = connected_components(graph, directed=False)
        got = connected_labels(n, pairs)
        assert got[0] == want[0] and np.array_equal(got[1], want[1])
