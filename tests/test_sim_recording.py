"""The simulator's outputs: byte-identical recordings per seed, one forest for every lane with
independent noise, truth.csv per CONTRACT, rig.toml, and the ``edge simulate`` command."""

from __future__ import annotations

import argparse
import csv
import hashlib
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from drivers.messages import CameraFrame, NmeaSentence
from edge.errors import ConfigError, InputError
from edge.recording.replay import iter_raw
from edge.rig import load_rig
from edge.sim.rigdefaults import DEFAULT_RIG_TOML
from edge.sim.run import SimConfig, simulate
from edge.sim.scene import make_scene
from edge.sim.truth import TRUTH_COLUMNS

FOREST_COLUMNS = ("tree_id", "latitude", "longitude", "east_m", "north_m", "dbh_cm")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def lanes(tmp_path_factory):
    """Lane 0 twice and lane 1 once, 1.2 s each, LiDAR and GNSS only (fast)."""
    out = {}
    for name, lane in (("a", 0), ("b", 0), ("c", 1)):
        d = tmp_path_factory.mktemp(f"lane_{name}")
        out[name] = simulate(d, SimConfig(seed=21, seconds=1.2, lane=lane, camera=False,
                                          imu=False, gnss_mode="rtk-float"))
    return out


def test_same_seed_gives_a_byte_identical_recording(lanes):
    a, b = lanes["a"], lanes["b"]
    assert _sha(a.recording) == _sha(b.recording)
    assert _sha(a.truth_csv) == _sha(b.truth_csv)
    assert a.counts == b.counts and a.counts["lidar_data"] > 800


def test_same_seed_gives_a_byte_identical_recording_with_camera_and_imu(tmp_path):
    cfg = SimConfig(seed=4, seconds=0.5, fps=4.0)
    r1 = simulate(tmp_path / "one", cfg)
    r2 = simulate(tmp_path / "two", cfg)
    assert r1.counts["camera"] == 2 and r1.counts["xbus"] == 50
    assert _sha(r1.recording) == _sha(r2.recording)
    frames = [m for m in iter_raw(r1.recording) if isinstance(m, CameraFrame)]
    assert frames[0].data[:2] == b"\xff\xd8" and frames[0].calibration.width == 1280
    # the labels beside the recording: one YOLO file per frame, named by its stamp, and COCO
    assert r1.labels_dir is not None
    assert sorted(p.stem for p in r1.labels_dir.glob("*.txt")) == sorted(
        str(f.sensor_ns) for f in frames)
    assert (r1.labels_dir / "coco.json").read_bytes() == (
        r2.labels_dir / "coco.json").read_bytes()
    r3 = simulate(tmp_path / "three", SimConfig(seed=5, seconds=0.5, camera=False))
    r4 = simulate(tmp_path / "four", SimConfig(seed=4, seconds=0.5, camera=False))
    assert _sha(r3.recording) != _sha(r4.recording)  # another seed, another recording


def test_lanes_share_the_forest_and_draw_their_own_noise(lanes):
    a, c = _rows(lanes["a"].truth_csv), _rows(lanes["c"].truth_csv)
    assert [{k: r[k] for k in FOREST_COLUMNS} for r in a] == [
        {k: r[k] for k in FOREST_COLUMNS} for r in c]
    assert [r["min_path_dist_m"] for r in a] != [r["min_path_dist_m"] for r in c]
    nmea = {k: [m.sentence for m in iter_raw(lanes[k].recording) if isinstance(m, NmeaSentence)]
            for k in ("a", "c")}
    gst_a = [s for s in nmea["a"] if s[3:6] == b"GST"]
    gst_c = [s for s in nmea["c"] if s[3:6] == b"GST"]
    assert gst_a == gst_c  # the same receiver model ...
    gga_a = [s.split(b",")[2:5] for s in nmea["a"] if s[3:6] == b"GGA"]
    gga_c = [s.split(b",")[2:5] for s in nmea["c"] if s[3:6] == b"GGA"]
    assert gga_a != gga_c  # ... but its own position and errors


def test_a_calibration_error_moves_the_lidar_and_nothing_else(lanes, tmp_path):
    """SimConfig.calibration_error mounts the LiDAR off its stated pose by an error drawn from
    the rig's sigmas: the same drive's GNSS stream, truth and written rig.toml are unchanged
    (the rig file states the nominal pose, as a real calibration does), its LiDAR packets are
    not."""
    res = simulate(tmp_path, SimConfig(seed=21, seconds=1.2, camera=False, imu=False,
                                       gnss_mode="rtk-float", calibration_error=True))
    nominal = lanes["a"]
    assert res.rig_toml.read_text() == nominal.rig_toml.read_text()
    assert _sha(res.truth_csv) == _sha(nominal.truth_csv)

    def streams(recording):
        nmea, lidar = [], []
        for m in iter_raw(recording):
            (nmea if isinstance(m, NmeaSentence) else lidar).append(
                m.sentence if isinstance(m, NmeaSentence) else bytes(m.data))
        return nmea, lidar

    (nmea0, lidar0), (nmea1, lidar1) = streams(nominal.recording), streams(res.recording)
    assert nmea0 == nmea1
    assert len(lidar0) == len(lidar1) and lidar0 != lidar1


def test_truth_csv_columns_and_geodesy(lanes):
    res = lanes["a"]
    with open(res.truth_csv, newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == TRUTH_COLUMNS
    rows = _rows(res.truth_csv)
    scene = make_scene(21)
    assert len(rows) == len(scene.stems) == res.n_trees
    lat = np.array([float(r["latitude"]) for r in rows])
    lon = np.array([float(r["longitude"]) for r in rows])
    e = np.array([float(r["east_m"]) for r in rows])
    n = np.array([float(r["north_m"]) for r in rows])
    up = np.array([s.position_enu[2] for s in scene.stems])
    e2, n2, _ = pymap3d.geodetic2enu(lat, lon, pymap3d.enu2geodetic(e, n, up, *scene.origin_llh)[2],
                                     *scene.origin_llh)
    np.testing.assert_allclose(e2, e, atol=2e-3)
    np.testing.assert_allclose(n2, n, atol=2e-3)
    dbh = np.array([float(r["dbh_cm"]) for r in rows])
    assert dbh.min() >= 10 and dbh.max() <= 70
    dist = np.array([float(r["min_path_dist_m"]) for r in rows])
    assert dist.min() >= 1.0  # no tree stands in the driving corridor


def test_rig_toml_is_the_contract_format_and_is_embedded(lanes):
    rig = load_rig(lanes["a"].rig_toml)
    assert rig.lidar.model == "VLP-16" and rig.gnss is not None and rig.camera is not None
    assert lanes["a"].rig_toml.read_text() == DEFAULT_RIG_TOML


def test_bad_settings_raise_typed_errors(tmp_path):
    with pytest.raises(InputError, match="lane 5"):
        simulate(tmp_path, SimConfig(lane=5, seconds=1))
    with pytest.raises(InputError, match="seconds"):
        simulate(tmp_path, SimConfig(seconds=0))
    with pytest.raises(InputError, match="gnss-hz"):
        simulate(tmp_path, SimConfig(seconds=1, gnss_hz=0.1))
    rig = DEFAULT_RIG_TOML.replace('model = "VLP-16"', 'model = "HDL-32E"')
    with pytest.raises(ConfigError, match="VLP-16"):
        simulate(tmp_path, SimConfig(seconds=1, rig_toml=rig))
    with pytest.raises(ConfigError):
        simulate(tmp_path, SimConfig(seconds=1, rig_toml="[lidar]\nmodel = 3\n"))


def test_the_simulate_command(tmp_path, capsys):
    from edge.cli import simulate as cmd

    parser = argparse.ArgumentParser()
    cmd.register(parser.add_subparsers())
    args = parser.parse_args(["simulate", "--out", str(tmp_path), "--seconds", "0.6", "--seed",
                              "2", "--trees", "12", "--camera", "off", "--gnss", "single",
                              "--lane", "1", "--gnss-hz", "5", "--quiet"])
    assert args.func(args) == 0
    assert "wrote" in capsys.readouterr().out
    assert len(_rows(tmp_path / "truth.csv")) == 12
    assert (tmp_path / "recording.mcap").stat().st_size > 100_000
    gga = [m.sentence for m in iter_raw(tmp_path / "recording.mcap")
           if isinstance(m, NmeaSentence) and m.sentence[3:6] == b"GGA"]
    assert gga and all(s.split(b",")[6] == b"1" for s in gga)  # single-point fix quality
    assert len(gga) == 3  # 0.6 s at 5 Hz
    bad = parser.parse_args(["simulate", "--out", str(tmp_path), "--lane", "9", "--quiet"])
    with pytest.raises(InputError):
        bad.func(bad)
