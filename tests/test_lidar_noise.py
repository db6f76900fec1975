"""The LiDAR's range noise read from the stem fits (edge.measure.noise_check) and the sigma a
run's windows are measured with (edge.pipeline.lidar_noise): the check's median and its reading,
the window from which a run measures with what it read, the state a checkpoint keeps, and a
replay of a simulated LiDAR three times quieter than its rig.toml says, with and without
measurement workers."""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest

from edge.daemon.worker import PipelineWorker
from edge.fusion.synthetic import T0_NS, observation
from edge.measure.noise_check import MIN_READINGS, MIN_SCALE, NoiseCheck
from edge.pipeline.config import EdgeConfig, LidarConfig
from edge.pipeline.lidar_noise import LidarNoise
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of, run_replay
from edge.recording import replay
from edge.sim.run import SimConfig, simulate


def readings(ratios):
    """Observations whose fits' residual over the expected one is each of ``ratios``."""
    return [dataclasses.replace(observation(T0_NS + k * 10**8, 1.0, 2.0, 30.0), features={
        "residual_rms_m": 0.027 * q, "nominal_rms_m": 0.027}) for k, q in enumerate(ratios)]


def test_the_check_reads_the_median_and_from_it_the_noise():
    check = NoiseCheck()
    assert check.median() is None and not check.quieter()
    check.add(readings([0.803, 0.862, 0.905, 1.403, 0.843]))
    check.add([observation(T0_NS, 1.0, 2.0, 30.0)])  # a reading with no fit figures
    assert check.median() == pytest.approx(0.862, abs=0.01)  # to a bin
    assert check.readings == 5 and not check.quieter()
    assert check.range_sigma_scale() is None  # too few readings to read it
    check.add(readings([0.85] * MIN_READINGS))
    assert check.range_sigma_scale() == 1.0
    quieter = NoiseCheck()
    quieter.add(readings([0.45] * MIN_READINGS))
    assert quieter.quieter()
    assert quieter.range_sigma_scale() == pytest.approx(0.4, abs=0.02)  # (0.45 - 0.25) / 0.5
    silent = NoiseCheck()
    silent.add(readings([0.1] * MIN_READINGS))
    assert silent.range_sigma_scale() == MIN_SCALE
    back = NoiseCheck.from_state(json.loads(json.dumps(quieter.state())))
    assert (back.counts == quieter.counts).all()


def test_the_run_measures_with_the_sigma_read_from_a_fixed_window_on(caplog):
    noise = LidarNoise(0.03, from_fits=True)
    lag = LidarNoise.LAG_WINDOWS
    assert noise.reading and noise.sigma_for(1) == 0.03
    noise.add(readings([0.45] * (MIN_READINGS - 1)), window=3)
    assert noise.reading  # one reading short
    with caplog.at_level(logging.WARNING):
        noise.add(readings([0.45]), window=4)
    assert not noise.reading and noise.scale == pytest.approx(0.4, abs=0.02)
    assert noise.from_window == 4 + lag + 1
    assert noise.sigma_for(4 + lag) == 0.03
    assert noise.sigma_for(5 + lag) == pytest.approx(0.012, abs=0.001)
    assert "range_sigma_from_fits" in caplog.text
    # readings of windows measured with the stated sigma still count; the others do not
    noise.add(readings([0.45] * 10), window=6)
    noise.add(readings([0.9] * 10), window=5 + lag)
    report = noise.report()
    assert report["readings"] == MIN_READINGS + 10 and report["quieter_than_stated"]
    assert report["range_sigma_m_applied"] == pytest.approx(0.012, abs=0.001)
    assert report["applied_from_window"] == 5 + lag
    again = LidarNoise(0.03, from_fits=True)
    again.restore(json.loads(json.dumps(noise.state())))
    assert again.report() == report
    assert again.sigma_for(5 + lag) == noise.sigma_for(5 + lag)


def test_without_from_fits_it_only_reports(caplog):
    noise = LidarNoise(0.03, from_fits=False)
    noise.add(readings([0.45] * 2 * MIN_READINGS), window=2)
    assert not noise.reading and noise.sigma_for(100) == 0.03
    with caplog.at_level(logging.WARNING):
        for _ in range(2):
            report = noise.report()
    assert report["quieter_than_stated"] and report["range_sigma_scale"] is None
    assert report["range_sigma_m_applied"] == 0.03
    assert caplog.text.count("set [lidar] range_sigma_m") == 1


@pytest.fixture(scope="module")
def quiet_recording(tmp_path_factory):
    """A VLP-16 with 1 cm of range noise whose rig.toml states the datasheet's 3 cm."""
    out = tmp_path_factory.mktemp("quiet")
    return simulate(out, SimConfig(seed=307, seconds=25.0, camera=False, n_trees=40,
                                   range_sigma_m=0.01)).recording


def test_a_quieter_lidar_is_read_and_the_same_with_workers(quiet_recording, tmp_path):
    here = run_replay(quiet_recording, tmp_path / "here", progress=False)
    check = here.report["lidar_noise_check"]
    assert check["range_sigma_m_stated"] == 0.03
    assert check["quieter_than_stated"] and check["readings"] >= MIN_READINGS
    # a third of the stated noise, read a little noisy (noise_check's module doc)
    assert 0.010 <= check["range_sigma_m_applied"] <= 0.018
    assert check["applied_from_window"] > LidarNoise.LAG_WINDOWS
    pooled = run_replay(quiet_recording, tmp_path / "pooled", progress=False, measure_workers=2)
    assert pooled.report["lidar_noise_check"] == check
    assert ((tmp_path / "pooled" / "inventory.csv").read_bytes()
            == (tmp_path / "here" / "inventory.csv").read_bytes())
    stated = EdgeConfig(lidar=LidarConfig(range_sigma_from_fits=False))
    off = run_replay(quiet_recording, tmp_path / "off", config=stated, progress=False)
    assert off.report["lidar_noise_check"]["range_sigma_scale"] is None
    assert ((tmp_path / "off" / "inventory.csv").read_bytes()
            != (tmp_path / "here" / "inventory.csv").read_bytes())


def test_a_deep_measurement_queue_reads_it_at_the_same_window(quiet_recording):
    """A queue deeper than LAG_WINDOWS gives the map of the in-process run (a window that the
    reading could still change waits for the windows before it: Pipeline._process)."""
    def trees(**kw):
        pipeline = Pipeline(rig_of(quiet_recording), **kw)
        try:
            replay(quiet_recording, pipeline, progress=False)
            pipeline.finish()
        finally:
            pipeline.close()
        return pipeline.lidar_noise.report(), [
            (t.tree_id, t.east_m, t.north_m, t.dbh_cm, t.sigma_dbh_cm)
            for t in pipeline.tree_map.trees()]

    here = trees()
    assert here[0]["applied_from_window"] is not None
    deep = trees(measure_workers=1, max_pending=3 * LidarNoise.LAG_WINDOWS, split_windows=True)
    assert deep == here


def test_a_daemon_restarted_after_the_reading_measures_with_it_from_its_first_window():
    noise = LidarNoise(0.03, from_fits=True)
    noise.add(readings([0.45] * MIN_READINGS), window=20)
    state = json.loads(json.dumps(noise.state()))
    replayed, restarted = LidarNoise(0.03, True), LidarNoise(0.03, True)
    replayed.restore(state)  # a replay feeds the old windows again: the same numbering
    restarted.restore(state, renumbered=True)
    assert replayed.sigma_for(1) == 0.03 and replayed.sigma_for(noise.from_window) < 0.03
    assert restarted.sigma_for(1) == replayed.sigma_for(noise.from_window)
    assert not restarted.reading


def test_the_daemon_keeps_the_reading_in_its_tree_store(quiet_recording, tmp_path):
    """edge run's pipeline thread saves the reading with the map (the store's cursor) and a
    restart with ``resume`` measures with it from its first window."""
    store = tmp_path / "trees.sqlite"
    before = Pipeline(rig_of(quiet_recording))
    before.lidar_noise.add(readings([0.45] * MIN_READINGS), window=20)
    saver = PipelineWorker(before, None, tmp_path, store_path=store, resume=True,
                           outputs_period_s=30.0)
    saver._open_store()
    saver._store.save(before.tree_map, cursor=saver._cursor())
    saver._store.close()
    after = Pipeline(rig_of(quiet_recording))
    loader = PipelineWorker(after, None, tmp_path, store_path=store, resume=True,
                            outputs_period_s=30.0)
    loader._open_store()
    loader._store.close()
    read = before.lidar_noise.sigma_for(21 + LidarNoise.LAG_WINDOWS)
    assert after.lidar_noise.sigma_for(1) == read
    assert after.lidar_noise.sigma_for(1) < 0.02
