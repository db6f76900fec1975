"""kill -9 and restart of a real ``edge replay`` process: the restarted run resumes from the tree
map checkpoint in --out and ends with the map of an uninterrupted run (byte-identical
inventory.csv, no duplicate trees); the Foxglove scene in DIR/trees.mcap matches the inventory."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.LocationFixes_pb2 import LocationFixes
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from edge.fusion.store import TreeStore
from edge.fusion.synthetic import T0_NS, observation
from edge.outputs.compare import compare_inventories, match_by_position
from edge.outputs.inventory import read_inventory
from edge.outputs.scene import ELLIPSE_95_D2, TOPIC_SITE_ORIGIN, TOPIC_TREES, TOPIC_TREES_GEO
from edge.pipeline.checkpoint import CHECKPOINT_FILE, Checkpoint, CheckpointSink, Cursor
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of, run_replay
from edge.recording.replay import iter_raw
from edge.sim.run import SimConfig, simulate

REPO = Path(__file__).resolve().parents[1]
SECONDS = 20.0
#: RTK float: every scan its own window, and the GNSS drift model in each tree (edge.fusion.drift)
#: is state the checkpoint must carry too
GNSS = "rtk-float"
#: a LiDAR quieter than its rig.toml says: the run reads its noise and measures the later windows
#: with it (edge.pipeline.lidar_noise), state the checkpoint must carry as well
RANGE_SIGMA_M = 0.01


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    return simulate(out, SimConfig(seed=3, seconds=SECONDS, camera=False, gnss_mode=GNSS,
                                   range_sigma_m=RANGE_SIGMA_M)).recording


@pytest.fixture(scope="module")
def reference(recording, tmp_path_factory) -> Path:
    """An uninterrupted replay."""
    out = tmp_path_factory.mktemp("reference")
    run_replay(recording, out, progress=False)
    return out


def _replay(recording: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "edge.cli.main", "replay", str(recording), "--out", str(out)]
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _cursor(db: Path) -> Cursor | None:
    """The committed cursor, read the way a second process would (read-only)."""
    if not db.exists():
        return None
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            row = con.execute("SELECT value FROM meta WHERE key = 'cursor'").fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    return Cursor.parse(row[0]) if row else None


def test_kill9_and_restart_give_the_same_map_without_duplicates(recording, reference, tmp_path):
    ref_report = json.loads((reference / "report.json").read_text())
    assert ref_report["checkpoint"]["checkpoints"] > 12
    # killed after the noise was read: the restarted run measures with what was read
    noise_from = ref_report["lidar_noise_check"]["applied_from_window"]
    assert noise_from is not None and ref_report["lidar_noise_check"]["range_sigma_scale"] < 1
    out = tmp_path / "run"
    proc = _replay(recording, out)
    db = out / CHECKPOINT_FILE
    killed_at = None
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        cursor = _cursor(db)
        if cursor is not None and cursor.windows >= max(10, noise_from - 5):
            os.kill(proc.pid, signal.SIGKILL)
            killed_at = cursor
            break
        time.sleep(0.02)
    proc.wait()
    assert killed_at is not None, f"the replay ended before it could be killed: {proc.stdout}"
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "inventory.csv").exists()
    left = _cursor(db)
    assert left is not None and not left.complete and left.windows >= killed_at.windows

    restart = _replay(recording, out)
    output, _ = restart.communicate(timeout=600)
    assert restart.returncode == 0, output
    report = json.loads((out / "report.json").read_text())
    assert report["checkpoint"]["resumed"] is True
    assert report["checkpoint"]["windows_restored"] == left.windows
    # the report is whole: what the windows before the restart counted came back with the map
    for section in ("counts", "rejections", "uncertainty_budget", "temporal_filters",
                    "lidar_noise_check"):
        assert report[section] == ref_report[section], section
    assert report["pipeline"]["counters"] == ref_report["pipeline"]["counters"]

    # the same map: bit for bit, and by the comparison users' CI runs
    assert (out / "inventory.csv").read_bytes() == (reference / "inventory.csv").read_bytes()
    expected, got = (
        read_inventory(reference / "inventory.csv"),
        read_inventory(out / "inventory.csv"),
    )
    assert expected
    diff = compare_inventories(expected, got, 0.5)
    assert not diff.regressed, diff.format()
    # no duplicates: every tree matches exactly one reference tree
    pairs = match_by_position(expected, got, 0.05)
    assert len(pairs) == len(expected) == len(got)
    assert len({r.tree_id for r in got}) == len(got)
    with TreeStore(db) as store:
        assert Cursor.parse(store.cursor).complete


def test_a_replay_holds_no_observations_and_hands_each_on_once(recording, tmp_path):
    """What keeps a long replay's memory flat: the checkpoint sink takes the observations from
    the pipeline as they are fused (the pipeline never holds one after a push) and hands each
    on once, in fusion order, as a pipeline that keeps them all has them; the store's log
    gets every one of them too."""
    rig = rig_of(recording)
    keeping = Pipeline(rig)
    for msg in iter_raw(recording):
        keeping.push(msg)
    keeping.finish()
    pipeline = Pipeline(rig)
    handed: list = []
    held = 0
    with Checkpoint.open(tmp_path / CHECKPOINT_FILE, "key") as checkpoint:
        sink = CheckpointSink(pipeline, checkpoint, on_observations=handed.extend)
        for msg in iter_raw(recording):
            sink.push(msg)
            held = max(held, len(pipeline.observations))
        sink.finish()
        logged = checkpoint.store.log()
    assert held == 0 and not pipeline.observations
    assert len(keeping.observations) > 50
    assert repr(handed) == repr(keeping.observations)
    assert len(logged) == len(handed) and checkpoint.saves > 10


def test_a_completed_run_is_replayed_afresh_and_deterministically(recording, reference, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(reference, out)  # a completed run, its checkpoint complete
    first = json.loads((out / "report.json").read_text())
    run_replay(recording, out, progress=False)
    second = json.loads((out / "report.json").read_text())
    assert second["checkpoint"]["resumed"] is False
    assert second["counts"] == first["counts"]
    assert (out / "inventory.csv").read_bytes() == (reference / "inventory.csv").read_bytes()


def test_checkpoint_of_another_input_or_damaged_is_discarded(tmp_path, caplog):
    from edge.fusion import TreeMap

    db = tmp_path / CHECKPOINT_FILE
    with TreeStore(db) as store:
        store.save(TreeMap(), cursor=Cursor("key-a", 7, 123, False).token())
    with Checkpoint.open(db, "key-a") as cp:
        assert cp.resumed == Cursor("key-a", 7, 123, False)
    with Checkpoint.open(db, "key-a", fresh=True) as cp:
        assert cp.resumed is None
    with TreeStore(db) as store:
        assert store.cursor is None
        store.save(TreeMap(), cursor=Cursor("key-a", 7, 123, False).token())
    with caplog.at_level(logging.WARNING), Checkpoint.open(db, "key-b") as cp:
        assert cp.resumed is None
    assert "starting fresh" in caplog.text
    with TreeStore(db) as store:
        assert store.cursor is None
    db.write_bytes(b"this is not a database" * 100)
    with Checkpoint.open(db, "key-a") as cp:
        assert cp.resumed is None


def _scene_messages(path: Path) -> dict[str, list]:
    types = {
        TOPIC_TREES: SceneUpdate,
        TOPIC_TREES_GEO: LocationFixes,
        TOPIC_SITE_ORIGIN: LocationFix,
    }
    out: dict[str, list] = {t: [] for t in types}
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            assert schema.encoding == "protobuf"
        for _, channel, message in reader.iter_messages():
            assert channel.message_encoding == "protobuf"
            out[channel.topic].append(
                (message.log_time, types[channel.topic].FromString(message.data))
            )
    return out


def test_trees_mcap_shows_the_inventory(reference):
    rows = read_inventory(reference / "inventory.csv")
    report = json.loads((reference / "report.json").read_text())
    messages = _scene_messages(reference / "trees.mcap")
    updates = messages[TOPIC_TREES]
    assert len(updates) == report["checkpoint"]["scene_updates"] >= SECONDS / 2
    times = [t for t, _ in updates]
    assert times == sorted(times)
    _, final = updates[-1]
    assert final.deletions[0].type == final.deletions[0].Type.ALL
    by_id = {int(e.id.split("/")[1]): e for e in final.entities}
    assert sorted(by_id) == sorted(r.tree_id for r in rows)
    for row in rows:
        e = by_id[row.tree_id]
        assert e.frame_id == "site"
        (cyl,) = e.cylinders
        assert cyl.pose.position.x == pytest.approx(row.east_m, abs=1e-3)
        assert cyl.pose.position.y == pytest.approx(row.north_m, abs=1e-3)
        assert cyl.size.x == pytest.approx(row.dbh_cm / 100, abs=1e-3)
        label = e.texts[0].text.split()
        assert label[0] == str(row.tree_id) and label[-1] == "cm"
        assert float(label[1]) == pytest.approx(row.dbh_cm, abs=0.051)
        assert float(label[3]) == pytest.approx(row.sigma_dbh_cm, abs=0.051)
        (ring,) = e.lines
        pts = np.array([(p.x - row.east_m, p.y - row.north_m) for p in ring.points])
        d2 = np.einsum("ki,ij,kj->k", pts, np.linalg.inv(row.cov_en), pts)
        np.testing.assert_allclose(d2, ELLIPSE_95_D2, rtol=0.05)
    # the map grows over the drive
    assert len(updates[0][1].entities) <= len(final.entities)
    (_, fixes) = messages[TOPIC_TREES_GEO][-1]
    lat = {f.frame_id: f.latitude for f in fixes.fixes}
    for row in rows:
        assert lat[f"tree/{row.tree_id}"] == pytest.approx(row.latitude, abs=1e-7)
    (_, origin) = messages[TOPIC_SITE_ORIGIN][-1]
    assert [origin.latitude, origin.longitude, origin.altitude] == report["site_origin"]


def test_report_carries_the_time_alignment_check(reference):
    check = json.loads((reference / "report.json").read_text())["time_alignment"]
    assert check["pair"] == "gnss-imu" and check["reference"] == "gnss_heading"
    assert check["samples"] > 100 and check["configured_gnss_time_offset_s"] == 0.0
    if check["observable"]:  # the simulated stamps are right: no significant residual
        assert abs(check["offset_s"]) < 3 * check["sigma_s"] and not check["warning"]


def test_an_observation_round_trips_through_the_checkpoint_log_exactly():
    """The log keeps every field of an observation, its tuples as tuples."""
    from edge.pipeline.checkpoint import observation_from_json, observation_json

    obs = observation(T0_NS, 1.25, -3.5, 31.7, view_azimuth_rad=0.3,
                      sigma_dbh_outline_cm=(0.7, 0.2, 0.1, 1 / 3))
    back = observation_from_json(observation_json(obs))
    assert back.sigma_dbh_outline_cm == obs.sigma_dbh_outline_cm
    assert back.view_azimuth_rad == obs.view_azimuth_rad
    assert np.array_equal(back.cov_en_random, obs.cov_en_random)
    assert observation_json(back) == observation_json(obs)
