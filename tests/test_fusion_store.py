"""The tree map in SQLite: exact round trip, and a process killed with SIGKILL mid-run then
restarted ends with the same map as an uninterrupted run (no duplicates)."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.store import StoreError, TreeStore, remove_store
from edge.fusion.synthetic import T0_NS, forest, observation, scans
from edge.outputs.inventory import format_inventory, rows_from_trees

REPO = Path(__file__).resolve().parents[1]
ORIGIN = (47.0, 8.0, 400.0)
N_TREES = 40
N_SCANS = 60

RUNNER = textwrap.dedent(
    f"""
    import sys, time
    import numpy as np
    from edge.fusion.store import TreeStore
    from edge.fusion.synthetic import forest, scans

    db, slow = sys.argv[1], sys.argv[2] == "slow"
    rng = np.random.default_rng(42)
    batches = scans(forest({N_TREES}, rng, spacing_m=1.0), {N_SCANS}, rng)
    with TreeStore(db) as store:
        treemap = store.load()
        for k in range(treemap.batches, len(batches)):
            treemap.update(batches[k])
            store.save(treemap)
            print(k, flush=True)
            if slow:
                time.sleep(0.05)
    print("done", flush=True)
    """
)


def _batches():
    rng = np.random.default_rng(42)
    return scans(forest(N_TREES, rng, spacing_m=1.0), N_SCANS, rng)


def _csv(treemap: TreeMap) -> bytes:
    return format_inventory(rows_from_trees(treemap.trees(), ORIGIN)).encode()


def test_save_load_round_trip_continues_exactly(tmp_path):
    batches = _batches()
    straight = TreeMap()
    for batch in batches:
        straight.update(batch)
    db = tmp_path / "map.sqlite"
    with TreeStore(db) as store:
        first = store.load()
        for k, batch in enumerate(batches[:25]):
            first.update(batch)
            store.save(first, cursor=f"scan-{k}")
    with TreeStore(db) as store:
        resumed = store.load()
        assert resumed.batches == 25 and store.cursor == "scan-24"
        assert [t.track_id for t in resumed.tracks()] == [t.track_id for t in first.tracks()]
        for a, b in zip(resumed.tracks(), first.tracks(), strict=True):
            assert np.array_equal(a.x, b.x) and np.array_equal(a.p_random, b.p_random)
            assert a.status is b.status and a.n_obs == b.n_obs
        for batch in batches[25:]:
            resumed.update(batch)
            store.save(resumed)
    assert _csv(resumed) == _csv(straight)
    assert len(straight.trees()) == N_TREES
    with TreeStore(db) as store:
        assert _csv(store.load()) == _csv(straight)
        assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_save_all_replaces_the_stored_state(tmp_path):
    batches = _batches()
    treemap = TreeMap(FusionConfig())
    for batch in batches[:5]:
        treemap.update(batch)
    with TreeStore(tmp_path / "a.sqlite") as store:
        store.save_all(treemap)
        assert _csv(store.load()) == _csv(treemap)


def test_sigkill_mid_run_then_restart_gives_the_uninterrupted_map(tmp_path):
    script = tmp_path / "runner.py"
    script.write_text(RUNNER)
    db = tmp_path / "map.sqlite"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(db), "slow"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip() != "done" and int(line) >= 15:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with TreeStore(db) as store:
        done = store.load().batches
    assert 16 <= done < N_SCANS  # killed mid-run, after some committed batches
    rerun = subprocess.run(
        [sys.executable, str(script), str(db), "fast"],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
        check=True,
    )
    lines = rerun.stdout.split()
    assert lines[0] == str(done) and lines[-1] == "done"  # resumed where the store was
    straight = TreeMap()
    for batch in _batches():
        straight.update(batch)
    with TreeStore(db) as store:
        restarted = store.load()
    assert len(restarted.trees()) == N_TREES  # no duplicates
    assert _csv(restarted) == _csv(straight)


def test_a_file_that_is_not_a_store_is_a_clear_error(tmp_path):
    bad = tmp_path / "inventory.csv"
    bad.write_bytes(b"tree_id,latitude\n1,2\n" * 100)
    with pytest.raises(StoreError, match=r"inventory\.csv"):
        TreeStore(bad).load()
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        db.execute("INSERT INTO meta VALUES ('schema_version', '999')")
    with pytest.raises(StoreError, match="schema 999"):
        TreeStore(other)


def test_remove_store_deletes_the_file_and_its_wal(tmp_path):
    db = tmp_path / "map.sqlite"
    treemap = TreeMap()
    for batch in _batches()[:8]:
        treemap.update(batch)
    store = TreeStore(db)
    store.save(treemap, cursor="c")
    assert db.exists() and db.with_name("map.sqlite-wal").exists()
    store.close()
    remove_store(db)
    assert not any(tmp_path.iterdir())
    remove_store(db)  # absent files are fine
    with TreeStore(db) as fresh:
        assert fresh.cursor is None and fresh.load().tracks() == []


def test_drift_moments_round_trip_bit_for_bit_and_a_v1_store_upgrades(tmp_path):
    from edge.fusion.synthetic import drive_by

    rng = np.random.default_rng(9)
    drive = drive_by(forest(12, rng, spacing_m=1.5), rng)
    half = len(drive.batches) // 2
    # an antenna moving east along the plot: the drift moments keep each reading's turn too
    antenna = [np.array([0.25 * k - 10.0, -6.0]) for k in range(len(drive.batches))]
    straight = TreeMap()
    for batch, cov, at in zip(drive.batches, drive.gnss_bias_cov_en, antenna, strict=True):
        straight.update(batch, cov, at)
    db = tmp_path / "map.sqlite"
    with TreeStore(db) as store:
        first = store.load()
        for batch, cov, at in zip(drive.batches[:half], drive.gnss_bias_cov_en[:half],
                                  antenna[:half], strict=True):
            first.update(batch, cov, at)
            store.save(first)
    with TreeStore(db) as store:
        resumed = store.load()
    drifts = [t.drift for t in resumed.tracks()]
    assert drifts and all(d is not None for d in drifts)
    for a, b in zip(resumed.tracks(), first.tracks(), strict=True):
        assert a.drift.sum_uu.any()
        for field in ("anchor_en", "sum_d", "sum_dd", "sum_c", "sum_u", "sum_du", "sum_uu"):
            assert np.array_equal(getattr(a.drift, field), getattr(b.drift, field))
        assert (a.drift.n, a.drift.sum_r, a.drift.sum_other) == (
            b.drift.n,
            b.drift.sum_r,
            b.drift.sum_other,
        )
    for batch, cov, at in zip(drive.batches[half:], drive.gnss_bias_cov_en[half:],
                              antenna[half:], strict=True):
        resumed.update(batch, cov, at)
    assert resumed.gnss_bias_tau_s() == straight.gnss_bias_tau_s()
    assert _csv(resumed) == _csv(straight)
    # stores of schema 1 (no drift column), 2 (no heading sums), 3 (no counts of the DBH
    # sequence), 4 (no outline sums), 5 (no outline variances), 6 (no ovality sums) and 7 (no
    # turn sums of the drift moments) open, upgraded; their tracks load without what they
    # lacked, one observation to each entry of the sequence, the whole DBH floor common, the
    # Kalman filter's DBH, the drift moments' readings as fused
    outline = ("dbh_outline", "dbh_outline_var", "dbh_ovality", "drift_turn")
    for version, dropped in (("1", ("drift", "heading", "dbh_counts", *outline)),
                             ("2", ("heading", "dbh_counts", *outline)),
                             ("3", ("dbh_counts", *outline)), ("4", outline),
                             ("5", outline[1:]), ("6", outline[2:]), ("7", ("drift_turn",))):
        old = tmp_path / f"v{version}.sqlite"
        with TreeStore(old) as store:
            store.save_all(first)
        with sqlite3.connect(old) as con:
            for column in dropped:
                con.execute(f"ALTER TABLE tracks DROP COLUMN {column}")
            con.execute(f"UPDATE meta SET value = '{version}' WHERE key = 'schema_version'")
        with TreeStore(old) as store:
            upgraded = store.load()
            assert [t.track_id for t in upgraded.tracks()] == [t.track_id for t in first.tracks()]
            assert all((t.heading is None) == ("heading" in dropped) for t in upgraded.tracks())
            if "dbh_counts" in dropped:
                assert all(np.array_equal(t.history.counts, np.ones(len(t.history)))
                           for t in upgraded.tracks())
            assert all((t.drift is None) == ("drift" in dropped) for t in upgraded.tracks())
            if "dbh_outline_var" in dropped:
                assert all(not t.floor_sums.outline_var_dbh.any() for t in upgraded.tracks())
            assert all((t.ovality is None) == ("dbh_ovality" in dropped)
                       for t in upgraded.tracks())
            assert all(t.drift is None or not t.drift.sum_uu.any() for t in upgraded.tracks())
            if "dbh_outline" in dropped:
                assert all(not t.floor_sums.outline_dbh.any() for t in upgraded.tracks())
            store.save_all(upgraded)
        with sqlite3.connect(old) as con:
            assert con.execute("SELECT value FROM meta WHERE key='schema_version'"
                               ).fetchone() == ("8",)


def test_outline_sums_round_trip_bit_for_bit(tmp_path):
    """The outline harmonics' sums (complex) and variances come back exactly, and so does the
    floor."""
    rng = np.random.default_rng(3)
    treemap = TreeMap()
    for k in range(12):
        treemap.update([
            observation(T0_NS + k * 100_000_000, 1.0 + rng.normal(0, 0.02), 2.0, 30.0,
                        sigma_dbh_systematic_cm=1.0, view_azimuth_rad=0.1 * k,
                        sigma_dbh_outline_cm=(0.8, 0.2, 0.1, 0.05))])
    db = tmp_path / "outline.sqlite"
    with TreeStore(db) as store:
        store.save_all(treemap)
    with TreeStore(db) as store:
        loaded = store.load()
    (a,), (b,) = list(loaded.tracks()), list(treemap.tracks())
    assert b.floor_sums.outline_dbh.any() and b.floor_sums.outline_var_dbh.any()
    assert np.array_equal(a.floor_sums.outline_dbh, b.floor_sums.outline_dbh)
    assert np.array_equal(a.floor_sums.outline_var_dbh, b.floor_sums.outline_var_dbh)
    assert np.array_equal(a.floor(), b.floor())
    assert np.array_equal(a.ovality.to_array(), b.ovality.to_array())
    ea, eb = a.estimate(FusionConfig()), b.estimate(FusionConfig())
    assert (ea.dbh_cm, ea.sigma_dbh_cm) == (eb.dbh_cm, eb.sigma_dbh_cm)
