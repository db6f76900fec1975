"""OakSource without a device: the no-device and no-depthai paths, the lazy import, the stamps,
and the draining thread run against depthai's own host-side queue and frame classes."""

from __future__ import annotations

import datetime
import io
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from PIL import Image

from drivers.messages import CameraFrame, RawMessage
from drivers.oak import (
    NO_DEPTHAI,
    NO_DEVICE,
    OakSource,
    OakUnavailable,
    SteadyToUtc,
    camera_frame_from_encoded,
    exposure_middle_ns,
    import_depthai,
    open_oak_or_none,
    timedelta_ns,
)
from drivers.oak_calibration import OakCalibrationError, calibration_from_intrinsics

REPO = Path(__file__).resolve().parents[1]
K_1280 = [[1100.0, 0.0, 638.25], [0.0, 1101.0, 401.5], [0.0, 0.0, 1.0]]
DIST = [-0.125, 0.0625, 0.0009765625, -0.00048828125, -0.03125]


class FrameSink:
    """A RawSink that keeps what it is given and says when it has ``expected`` frames."""

    def __init__(self, expected: int, fail_first: int = 0) -> None:
        self.frames: list[CameraFrame] = []
        self.expected = expected
        self.fail_first = fail_first
        self.calls = 0
        self.done = threading.Event()

    def push(self, msg: RawMessage) -> None:
        self.calls += 1
        try:
            if self.calls <= self.fail_first:
                raise RuntimeError("sink full")
            assert isinstance(msg, CameraFrame)
            self.frames.append(msg)
        finally:
            if self.calls >= self.expected:
                self.done.set()


def _jpeg(seed: int) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (32, 20), (seed * 20 % 256, 80, 160)).save(out, "JPEG", quality=90)
    return out.getvalue()


def _dai():
    return pytest.importorskip("depthai", reason="depthai (the 'oak' extra) is not installed")


def _encoded(dai, sequence: int, stamp_us: int, transformation=None):
    frame = dai.EncodedFrame()
    frame.setSequenceNum(sequence)
    frame.setTimestamp(datetime.timedelta(microseconds=stamp_us))
    frame.setData(list(_jpeg(sequence)))
    frame.setProfile(dai.EncodedFrame.Profile.JPEG)
    if transformation is not None:
        frame.setTransformation(transformation)
    return frame


# -- no device, no depthai ----------------------------------------------------------------------


def test_no_device_gives_none_and_one_line(caplog) -> None:
    dai = _dai()
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached: the no-device path cannot be exercised")
    sink = FrameSink(1)
    with caplog.at_level(logging.DEBUG, logger="drivers"):
        assert open_oak_or_none(sink) is None
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["no OAK camera found: continuing LiDAR-only"]
    assert sink.calls == 0


def test_start_without_device_raises_typed_error() -> None:
    dai = _dai()
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached")
    source = OakSource(FrameSink(1))
    with pytest.raises(OakUnavailable, match=NO_DEVICE) as info:
        source.start()
    assert not info.value.missing_depthai
    assert not source.running
    source.stop()  # harmless after a failed start


def test_depthai_missing_gives_none_and_the_not_installed_line(monkeypatch, caplog) -> None:
    monkeypatch.setitem(sys.modules, "depthai", None)  # makes `import depthai` raise ImportError
    with caplog.at_level(logging.DEBUG, logger="drivers"):
        assert open_oak_or_none(FrameSink(1), fps=5) is None
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [f"{NO_DEPTHAI}: continuing LiDAR-only"]
    assert lines[0].startswith("depthai not installed")
    with pytest.raises(OakUnavailable) as info:
        import_depthai()
    assert info.value.missing_depthai


def test_no_device_path_prints_exactly_one_line_in_a_fresh_process() -> None:
    """depthai's own native logging stays quiet too (it warns about USB on import)."""
    dai = _dai()
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached")
    code = (
        "import logging, sys\n"
        "logging.basicConfig(level=logging.INFO, stream=sys.stderr, format='%(message)s')\n"
        "from drivers.oak import open_oak_or_none\n"
        "print(open_oak_or_none(None))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DEPTHAI_LEVEL"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True
    )
    assert done.stdout.strip() == "None"
    assert done.stderr.strip().splitlines() == ["no OAK camera found: continuing LiDAR-only"]


def test_drivers_import_without_depthai_and_do_not_load_it() -> None:
    code = (
        "import sys\n"
        "import drivers.oak, drivers.oak_calibration, drivers.images, drivers.messages\n"
        "assert 'depthai' not in sys.modules, 'drivers.oak imported depthai eagerly'\n"
        "sys.modules['depthai'] = None\n"
        "from drivers.oak import OakUnavailable, open_oak_or_none\n"
        "assert open_oak_or_none(None) is None\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_bad_options_are_value_errors() -> None:
    sink = FrameSink(1)
    for options in (
        {"width": 0},
        {"height": 801},
        {"fps": 0},
        {"jpeg_quality": 101},
        {"queue_size": 0},
    ):
        with pytest.raises(ValueError):
            OakSource(sink, **options)


# -- stamps -------------------------------------------------------------------------------------


def test_timedelta_ns_is_exact_for_large_stamps() -> None:
    td = datetime.timedelta(days=20_000, seconds=12_345, microseconds=678_901)
    assert timedelta_ns(td) == ((20_000 * 86_400 + 12_345) * 1_000_000 + 678_901) * 1_000
    assert timedelta_ns(datetime.timedelta(microseconds=-1)) == -1_000


def test_exposure_middle_is_half_an_exposure_before_the_stamp() -> None:
    stamp = datetime.timedelta(seconds=1000, microseconds=500)
    assert exposure_middle_ns(stamp, datetime.timedelta(milliseconds=20)) == (
        1_000_000_500_000 - 10_000_000
    )
    assert exposure_middle_ns(stamp, datetime.timedelta(0)) == 1_000_000_500_000


def test_steady_to_utc_takes_the_tightest_bracket() -> None:
    # Scripted clocks: sample 1 brackets 100 ns, sample 2 brackets 10 ns (and wins).
    steady = iter([1_000, 1_100, 5_000, 5_010, 9_000])
    wall = iter([1_700_000_000_000_000_000, 1_700_000_000_000_004_000])
    clock = SteadyToUtc(lambda: next(steady), lambda: next(wall), samples=2)
    assert clock.bracket_ns == 10
    assert clock.offset_ns == 1_700_000_000_000_004_000 - 5_005
    assert clock.to_utc_ns(6_005) == 1_700_000_000_000_005_000
    with pytest.raises(ValueError):
        SteadyToUtc(time.monotonic_ns, samples=0)


def test_steady_to_utc_with_depthai_clock_maps_now_to_now() -> None:
    dai = _dai()
    clock = SteadyToUtc(lambda: timedelta_ns(dai.Clock.now()))
    before = time.time_ns()
    mapped = clock.to_utc_ns(timedelta_ns(dai.Clock.now()))
    after = time.time_ns()
    # dai.Clock has microsecond resolution, plus the bracket: a couple of microseconds.
    assert before - 5_000 <= mapped <= after + 5_000


def test_camera_frame_from_encoded_keeps_bytes_and_maps_the_stamp() -> None:
    dai = _dai()
    clock = SteadyToUtc(time.monotonic_ns)
    frame = _encoded(dai, 3, 123_456_789)
    cal = calibration_from_intrinsics(K_1280, (1280, 800), (1280, 800), DIST)
    msg = camera_frame_from_encoded(frame, host_ns=42, clock=clock, calibration=cal)
    assert msg.data == _jpeg(3)
    assert msg.format == "jpeg"
    assert msg.host_ns == 42
    assert msg.sensor_ns == 123_456_789_000 + clock.offset_ns  # exposure 0 on a host frame
    assert msg.calibration is cal


# -- the draining thread on a real depthai queue ----------------------------------------------


def _transformation(dai, coefficients=DIST):
    return dai.ImgTransformation(1280, 800, K_1280, dai.CameraModel.Perspective, coefficients)


def test_bounded_non_blocking_queue_newest_frames_win() -> None:
    dai = _dai()
    queue = dai.MessageQueue("oak", 4, False)
    for sequence in range(10):  # the host is "behind": 10 frames into a queue of 4
        queue.send(_encoded(dai, sequence, 1_000_000 + 100_000 * sequence, _transformation(dai)))
    sink = FrameSink(4)
    source = OakSource(sink, queue_size=4)
    clock = SteadyToUtc(time.monotonic_ns)
    before = time.time_ns()
    source.attach(queue, clock, dai.MessageQueue.QueueException)
    assert sink.done.wait(10.0)
    source.stop()
    assert not source.running and source.error is None
    expected = [clock.to_utc_ns((1_000_000 + 100_000 * s) * 1_000) for s in (6, 7, 8, 9)]
    assert [f.sensor_ns for f in sink.frames] == expected  # the oldest 6 were dropped
    assert [f.data for f in sink.frames] == [_jpeg(s) for s in (6, 7, 8, 9)]
    assert all(before <= f.host_ns <= time.time_ns() for f in sink.frames)
    assert source.frames_pushed == 4
    want = calibration_from_intrinsics(K_1280, (1280, 800), (1280, 800), DIST)
    assert all(f.calibration == want for f in sink.frames)
    assert all(f.calibration is sink.frames[0].calibration for f in sink.frames)  # reused


def test_sequence_gaps_count_dropped_frames_and_sink_errors_are_counted() -> None:
    dai = _dai()
    queue = dai.MessageQueue("oak", 8, False)
    for sequence in (0, 1, 2, 5, 6, 9):
        queue.send(_encoded(dai, sequence, 2_000_000 + sequence, _transformation(dai)))
    sink = FrameSink(6, fail_first=2)
    source = OakSource(sink, queue_size=8)
    source.attach(queue, SteadyToUtc(time.monotonic_ns), dai.MessageQueue.QueueException)
    assert sink.done.wait(10.0)
    source.stop()
    assert source.frames_dropped == 2 + 2  # 3, 4 and 7, 8 never came
    assert source.frames_failed == 2  # the first two pushes failed; the thread carried on
    assert source.frames_pushed == 4
    assert [f.data for f in sink.frames] == [_jpeg(s) for s in (2, 5, 6, 9)]


def test_frame_without_intrinsics_uses_the_eeprom_calibration() -> None:
    dai = _dai()
    queue = dai.MessageQueue("oak", 4, False)
    queue.send(_encoded(dai, 0, 1))  # no transformation: size 0x0
    queue.send(_encoded(dai, 1, 2, _transformation(dai, coefficients=[])))  # no coefficients
    sink = FrameSink(2)
    source = OakSource(sink)
    eeprom = calibration_from_intrinsics(
        [[1485.0, 0.0, 957.5], [0.0, 1486.25, 541.75], [0.0, 0.0, 1.0]],
        (1920, 1080),
        (1280, 800),
        DIST,
    )
    source.calibration = eeprom  # what start() reads off the device
    source.attach(queue, SteadyToUtc(time.monotonic_ns), dai.MessageQueue.QueueException)
    assert sink.done.wait(10.0)
    source.stop()
    first, second = sink.frames
    assert first.calibration == eeprom
    assert second.calibration is not None
    assert (second.calibration.fx, second.calibration.cx) == (1100.0, 638.25)  # the frame's
    assert second.calibration.dist == eeprom.dist  # distortion is scale-invariant: EEPROM's


def test_queue_closed_under_the_thread_is_reported() -> None:
    dai = _dai()
    queue = dai.MessageQueue("oak", 4, False)
    source = OakSource(FrameSink(1))
    source.attach(queue, SteadyToUtc(time.monotonic_ns), dai.MessageQueue.QueueException)
    queue.close()  # as when the device goes away
    deadline = time.monotonic() + 10.0
    while source.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not source.running
    assert source.error is not None and "closed" in str(source.error)
    source.stop()


def test_oak_frames_and_calibration_are_written_into_a_recording(tmp_path: Path) -> None:
    dai = _dai()
    recording = pytest.importorskip("edge.recording", reason="edge.recording not importable")
    queue = dai.MessageQueue("oak", 4, False)
    for sequence in range(3):
        queue.send(_encoded(dai, sequence, 5_000_000 + 100_000 * sequence, _transformation(dai)))
    path = tmp_path / "oak.mcap"
    with recording.Recorder(path) as recorder:
        source = OakSource(recorder)
        source.attach(queue, SteadyToUtc(time.monotonic_ns), dai.MessageQueue.QueueException)
        deadline = time.monotonic() + 10.0
        while source.frames_pushed < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        source.stop()
    replayed = list(recording.iter_raw(path))
    assert len(replayed) == 3
    assert [f.data for f in replayed] == [_jpeg(s) for s in range(3)]
    want = calibration_from_intrinsics(K_1280, (1280, 800), (1280, 800), DIST)
    assert all(isinstance(f, CameraFrame) and f.calibration == want for f in replayed)


def test_device_without_calibration_uses_the_fallback_or_says_what_to_do(caplog) -> None:
    dai = _dai()
    empty = dai.CalibrationHandler()  # what an uncalibrated device reads back
    rig_camera = calibration_from_intrinsics(K_1280, (1280, 800), (1280, 800), DIST)
    source = OakSource(FrameSink(1), fallback_calibration=rig_camera)
    with caplog.at_level(logging.WARNING, logger="drivers.oak"):
        assert source.calibration_for(empty, dai.CameraBoardSocket.CAM_A) is rig_camera
    assert any("fallback" in r.getMessage() for r in caplog.records)
    with pytest.raises(OakCalibrationError, match=r"\[camera\]"):
        OakSource(FrameSink(1)).calibration_for(empty, dai.CameraBoardSocket.CAM_A)
    wrong_size = OakSource(FrameSink(1), width=640, height=400, fallback_calibration=rig_camera)
    with pytest.raises(OakCalibrationError, match="640x400"):
        wrong_size.calibration_for(empty, dai.CameraBoardSocket.CAM_A)


def test_a_message_that_is_not_an_encoded_frame_costs_only_itself() -> None:
    dai = _dai()
    queue = dai.MessageQueue("oak", 4, False)
    queue.send(_encoded(dai, 0, 10, _transformation(dai)))
    queue.send(dai.Buffer())  # no exposure, no transformation: cannot become a CameraFrame
    queue.send(_encoded(dai, 2, 30, _transformation(dai)))
    sink = FrameSink(2)
    source = OakSource(sink)
    source.attach(queue, SteadyToUtc(time.monotonic_ns), dai.MessageQueue.QueueException)
    assert sink.done.wait(10.0)
    source.stop()
    assert source.frames_failed == 1
    assert [f.data for f in sink.frames] == [_jpeg(0), _jpeg(2)]
    assert source.error is None
