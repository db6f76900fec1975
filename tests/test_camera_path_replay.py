"""The camera path end to end: a simulated camera-on recording through ``edge replay --camera
on``, with the committed ONNX stem detector and with the simulator's labels played back as a
recorded stream of detections."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivers.messages import CameraFrame
from edge.cli.main import main
from edge.errors import InputError
from edge.outputs.evaluate import common_plane, read_truth
from edge.outputs.inventory import read_inventory
from edge.perception.detection import Detection
from edge.pipeline import window_queue
from edge.pipeline.camera import DEFAULT_MODEL, REPO_ROOT, decode_frame
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of, run_replay
from edge.pipeline.window_pool import WindowPool
from edge.pipeline.window_queue import WindowQueue
from edge.recording.replay import iter_raw
from edge.sim.run import SimConfig, simulate

MODEL = REPO_ROOT / DEFAULT_MODEL


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("camsim")
    simulate(out, SimConfig(seed=11, seconds=10.0, camera=True))
    return out


class LabelDetections:
    """The simulator's per-frame labels (labels/coco.json) as a recorded stream of detections:
    each decoded image is recognised by its content and answered with its frame's labelled
    boxes (score 1)."""

    def __init__(self, sim_dir: Path) -> None:
        coco = json.loads((sim_dir / "labels" / "coco.json").read_text())
        by_image: dict[int, list[Detection]] = {}
        for a in coco["annotations"]:
            x, y, w, h = a["bbox"]
            by_image.setdefault(a["image_id"], []).append(Detection((x, y, x + w, y + h), 1.0))
        by_t = {im["t_ns"]: by_image.get(im["id"], []) for im in coco["images"]}
        self.by_image: dict[str, list[Detection]] = {}
        for msg in iter_raw(sim_dir / "recording.mcap"):
            if isinstance(msg, CameraFrame):
                self.by_image[self.key(decode_frame(msg, 1))] = by_t[msg.sensor_ns]
        self.unknown = 0

    @staticmethod
    def key(image: np.ndarray) -> str:
        return hashlib.sha1(image.tobytes()).hexdigest()

    def detect(self, image: np.ndarray) -> list[Detection]:
        found = self.by_image.get(self.key(image))
        if found is None:
            self.unknown += 1
            return []
        return found


class PidLoggingLabels(LabelDetections):
    """LabelDetections that write the id of the process each detection runs in to a file."""

    def __init__(self, sim_dir: Path, log: Path) -> None:
        super().__init__(sim_dir)
        self.log = log

    def detect(self, image: np.ndarray) -> list[Detection]:
        with self.log.open("a") as f:
            f.write(f"{os.getpid()}\n")
        return super().detect(image)


@pytest.mark.parametrize("in_flight", [1000, 0])  # every job sent at once / none sent
def test_a_frame_is_detected_in_the_process_that_runs_its_window(sim, tmp_path, monkeypatch,
                                                                in_flight) -> None:
    """The detector runs with the window's stage: in the worker for the windows it runs (off
    the LiDAR path's process), here for those this process runs; once per window's frame."""
    log = tmp_path / "pids.txt"
    monkeypatch.setattr(WindowQueue, "IN_FLIGHT_PER_WORKER", in_flight)
    out = run_replay(sim / "recording.mcap", tmp_path / "out", camera=True, progress=False,
                     detector=PidLoggingLabels(sim, log), measure_workers=1)
    pids = log.read_text().split()
    camera = out.report["pipeline"]["camera"]
    assert len(pids) == camera["frames_detected"] == out.report["pipeline"]["counters"][
        "windows_camera"] > 10
    here = str(os.getpid())
    assert set(pids) == ({here} if in_flight == 0 else set(pids) - {here})
    assert len(set(pids)) == 1


def test_labelled_detections_select_stems_that_are_in_the_truth(sim, tmp_path) -> None:
    det = LabelDetections(sim)
    # in-process: the detector's own count of unknown images is this process's
    out = run_replay(sim / "recording.mcap", tmp_path / "cam", camera=True, detector=det,
                     measure_workers=0)
    assert det.unknown == 0
    counters = out.report["pipeline"]["counters"]
    camera = out.report["pipeline"]["camera"]
    assert counters["windows_camera"] > 0.9 * (counters["windows_camera"]
                                               + counters.get("windows_lidar_only", 0))
    assert counters["candidates_camera"] > 0 and counters["lidar_out_of_view"] > 0
    # about two frames a second decoded and detected; the rest released undecoded
    assert camera["frames_detected"] == counters["windows_camera"]
    assert camera["frames_skipped"] > 3 * camera["frames_detected"]
    rows = read_inventory(tmp_path / "cam" / "inventory.csv")
    truth = read_truth(sim / "truth.csv")
    p_inv, p_truth = common_plane(rows, truth)
    from_camera = [i for i, r in enumerate(rows) if "camera" in r.based_on]
    assert from_camera
    for i in from_camera:
        d = np.hypot(*(p_truth - p_inv[i]).T)
        k = int(np.argmin(d))
        assert d[k] < 0.3, (rows[i], truth[k])
        assert abs(rows[i].dbh_cm - truth[k].dbh_cm) < 4 * rows[i].sigma_dbh_cm + 1.0
    budget = out.report["uncertainty_budget"]["observation_dbh_sigma_cm_rms"]
    assert budget["segmentation"] > 0


def test_a_rig_without_a_camera_is_an_input_error(sim, tmp_path) -> None:
    rig = replace(rig_of(sim / "recording.mcap"), camera=None)
    with pytest.raises(InputError, match=r"\[camera\]"):
        run_replay(sim / "recording.mcap", tmp_path, rig=rig, camera=True)


@pytest.mark.skipif(not MODEL.is_file(), reason=f"{MODEL} not built yet")
def test_replay_camera_on_runs_the_onnx_detector_deterministically(sim, tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    rec = str(sim / "recording.mcap")
    assert main(["replay", rec, "--out", str(a), "--camera", "on"]) == 0
    assert main(["replay", rec, "--out", str(b), "--camera", "on"]) == 0
    assert (a / "inventory.csv").read_bytes() == (b / "inventory.csv").read_bytes()
    report = json.loads((a / "report.json").read_text())
    camera = report["pipeline"]["camera"]
    assert camera["frames_detected"] > 10 and camera["detections"] > camera["frames_detected"]
    assert report["pipeline"]["counters"]["candidates_camera"] > 0
    assert "camera_detect" in report["timings_s"]
    rows = read_inventory(a / "inventory.csv")
    assert any("camera" in r.based_on for r in rows)


def test_without_opencv_lidar_only_replays_run_and_the_camera_path_says_what_is_missing(
        sim, tmp_path) -> None:
    """OpenCV is an extra (sim, oak), not a core dependency: on an install without it a
    LiDAR-only replay runs, and ``--camera on`` is a ConfigError naming what to install."""
    code = textwrap.dedent("""
        import sys
        sys.modules["cv2"] = None  # as on an install without OpenCV: import cv2 fails
        from edge.errors import ConfigError
        from edge.pipeline.run import run_replay
        rec, out = sys.argv[1], sys.argv[2]
        done = run_replay(rec, out + "/off", camera=False, progress=False)
        print(len(done.rows))
        try:
            run_replay(rec, out + "/on", camera=True, progress=False)
        except ConfigError as exc:
            print(exc)
    """)
    run = subprocess.run([sys.executable, "-c", code, str(sim / "recording.mcap"), str(tmp_path)],
                         capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    rows, error = run.stdout.splitlines()[-2:]
    assert int(rows) > 0
    assert "OpenCV, which is not installed" in error and "--camera off" in error
    with_opencv = tmp_path / "with_opencv"
    run_replay(sim / "recording.mcap", with_opencv, camera=False, progress=False)
    assert read_inventory(tmp_path / "off" / "inventory.csv") == read_inventory(
        with_opencv / "inventory.csv")


def test_camera_on_without_camera_images_is_an_input_error(tmp_path) -> None:
    from drivers.messages import NmeaSentence
    from edge.recording.recorder import Recorder
    from edge.sim.rigdefaults import DEFAULT_RIG_TOML

    rec = tmp_path / "gnss_only.mcap"
    with Recorder(rec, rig_toml=DEFAULT_RIG_TOML) as recorder:
        for k in range(5):
            t = 1_780_000_000_000_000_000 + k * 200_000_000
            recorder.push(NmeaSentence(t, t, b"$GPGGA,000000.00,,,,,0,00,,,M,,M,,*66"))
    with pytest.raises(InputError, match="no camera images"):
        run_replay(rec, tmp_path / "out", camera=True)
    assert main(["replay", str(rec), "--out", str(tmp_path / "cli"), "--camera", "on"]) == 2


@pytest.mark.skipif(not MODEL.is_file(), reason=f"{MODEL} not built yet")
@pytest.mark.parametrize(("in_flight", "start"), [(2, "fork"), (2, "spawn"), (0, "auto")])
def test_camera_windows_in_a_worker_or_taken_back_match_in_process(sim, tmp_path, monkeypatch,
                                                                   in_flight, start) -> None:
    """The window stage with its frame, detected where the stage runs (the ONNX detector: a
    worker opens its own session on the model file, forked as in a replay or spawned as in the
    daemon), gives the same map in the worker, in this process after the worker fell behind
    (in_flight 0: ``WindowQueue._collect`` takes the newest jobs not sent yet), and in-process;
    the camera counters (one detection per frame) too."""
    rec = sim / "recording.mcap"
    inline = run_replay(rec, tmp_path / "inline", camera=True, progress=False, measure_workers=0)
    monkeypatch.setattr(WindowQueue, "IN_FLIGHT_PER_WORKER", in_flight)
    monkeypatch.setattr(window_queue, "WindowPool", functools.partial(WindowPool, start=start))
    pooled = run_replay(rec, tmp_path / "pooled", camera=True, progress=False, measure_workers=1)
    a = (tmp_path / "inline" / "inventory.csv").read_bytes()
    assert a == (tmp_path / "pooled" / "inventory.csv").read_bytes() and a.count(b"\n") > 3
    for key in ("counts", "rejections", "pipeline"):
        assert json.dumps(inline.report[key]) == json.dumps(pooled.report[key]), key
    assert inline.report["pipeline"]["counters"]["candidates_camera"] > 0


def _camera_pipeline(sim: Path, **kwargs) -> Pipeline:
    """Every message of the camera recording pushed into a camera-path Pipeline(**kwargs)."""
    config = EdgeConfig()
    config = replace(config, camera=replace(config.camera, enabled=True))
    pipeline = Pipeline(rig_of(sim / "recording.mcap"), config, **kwargs)
    for msg in iter_raw(sim / "recording.mcap"):
        pipeline.push(msg)
    pipeline.finish()
    return pipeline


@pytest.fixture(scope="module")
def float_sim(tmp_path_factory) -> Path:
    """RTK float: the GNSS sigma keeps sweeps from being merged, each is its own window."""
    out = tmp_path_factory.mktemp("camsim_float")
    simulate(out, SimConfig(seed=12, seconds=6.0, camera=True, gnss_mode="rtk-float"))
    return out


@pytest.mark.skipif(not MODEL.is_file(), reason=f"{MODEL} not built yet")
@pytest.mark.parametrize(("drive", "split", "in_flight"),
                         [("sim", True, 2), ("sim", False, 0), ("float_sim", True, 2)])
def test_with_detection_in_the_workers_only_this_process_never_opens_the_detector(
        request, monkeypatch, drive, split, in_flight) -> None:
    """``detect_here`` False (the daemon): a split window's frame is detected by the worker
    before its parts run, most of them sent ahead while the window is being assembled (windows
    of five sweeps, and under RTK float single sweeps until the track fit can merge them), and a
    window with a frame is never
    taken back from the worker (in_flight 0: none is sent until this process must wait, then
    the worker gets it), so this process opens no onnxruntime session; the map and every count
    are the same as in-process, where the one detector is this process's."""
    sim = request.getfixturevalue(drive)
    inline = _camera_pipeline(sim)
    assert inline.settings.camera is not None and inline.settings.camera.detector is not None
    monkeypatch.setattr(WindowQueue, "IN_FLIGHT_PER_WORKER", in_flight)
    pooled = _camera_pipeline(sim, measure_workers=1, split_windows=split, detect_here=False)
    assert pooled.settings.camera is not None and pooled.settings.camera.detector is None
    queue = pooled.window_queue
    assert (queue.windows_split > 10) == split
    if drive == "float_sim":  # single sweeps until the track fit has 8 fixes, then five
        lidar = inline.lidar.counters
        assert lidar["windows_track_fit"] > 0
        assert 0.2 * lidar["scans"] <= inline.windows <= 0.5 * lidar["scans"]
    if split:  # the frames sent ahead are those their windows take, all but a few
        assert queue.early_detections - 3 <= queue.early_used <= queue.early_detections
        assert queue.early_used >= 0.8 * inline.counters["windows_camera"]
    else:
        assert queue.early_detections == 0
    assert pooled.counters["windows_camera"] == inline.counters["windows_camera"] > 10
    assert pooled.counter_report() == inline.counter_report()
    assert (pooled.counters, pooled.rejections) == (inline.counters, inline.rejections)
    assert repr(pooled.tree_map.trees()) == repr(inline.tree_map.trees())


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_a_worker_that_cannot_open_the_detector_fails_the_pipeline_at_its_start(
        sim, monkeypatch, tmp_path, start) -> None:
    """With detection in the workers only, a missing model is the worker's error at its
    start (the pool waits for it to be ready), raised where the pipeline is built, as it is
    when this process opens the detector."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(window_queue, "WindowPool", functools.partial(WindowPool, start=start))
    config = EdgeConfig()
    config = replace(config, camera=replace(config.camera, enabled=True, model="no_such.onnx"))
    rig = rig_of(sim / "recording.mcap")
    for detect_here in (False, True):
        with pytest.raises(InputError, match=r"camera.model: no_such.onnx not found"):
            Pipeline(rig, config, measure_workers=1, detect_here=detect_here)
