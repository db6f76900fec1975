"""The camera path's two halves: the intake (which frame each window takes, which are released
undecoded, what it counts) and the frame detector (decoding at a reduced size, the score
threshold, boxes back in original pixels); the camera config."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from drivers.messages import CameraCalibration, CameraFrame
from edge.errors import ConfigError, InputError
from edge.perception.detection import Detection
from edge.pipeline.camera import (
    CameraIntake,
    CameraPathConfig,
    FrameDetector,
    decode_frame,
    resolve_model,
)
from edge.pipeline.config import parse_config

CAL = CameraCalibration(320, 200, 200.0, 200.0, 160.0, 100.0)
T0 = 1_780_000_000_000_000_000


def jpeg(value: int) -> bytes:
    """A 320 x 200 JPEG whose left half is ``value`` grey and right half black."""
    img = np.zeros((200, 320, 3), np.uint8)
    img[:, :160] = value
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def frame(k: int, data: bytes | None = None) -> CameraFrame:
    """Frame ``k`` of a 10 fps stream."""
    t = T0 + k * 100_000_000
    data = jpeg((10 * k + 5) % 250) if data is None else data
    return CameraFrame(t + 35_000_000, t, data, "jpeg", CAL)


class GreyDetector:
    """Finds the bright left half of the frame (a real, if simple, image detector): its box in
    the pixels of the image it is given, with the image's grey level / 255 as the score."""

    def __init__(self) -> None:
        self.shapes: list[tuple[int, ...]] = []

    def detect(self, image: np.ndarray) -> list[Detection]:
        self.shapes.append(image.shape)
        cols = np.flatnonzero(image[:, :, 0].mean(axis=0) > 2)
        if len(cols) == 0:
            return []
        score = float(image[:, cols, 0].mean()) / 255
        return [Detection((float(cols[0]), 0.0, float(cols[-1] + 1), float(image.shape[0])),
                          score)]


def detect(config: CameraPathConfig, det, f: CameraFrame, counters: Counter | None = None):
    seconds: Counter[str] = Counter()
    found = FrameDetector(config, det).detect(f, Counter() if counters is None else counters,
                                              seconds)
    assert set(seconds) == ({"camera_decode", "camera_detect"} if found else {"camera_decode"})
    return found


def test_each_window_takes_the_frame_nearest_its_mid_time() -> None:
    intake = CameraIntake(CameraPathConfig(enabled=True))
    for k in range(20):
        intake.push(frame(k))
    assert intake.frame_for(T0 + 520_000_000).sensor_ns == T0 + 500_000_000
    assert intake.frame_for(T0 + 540_000_000).sensor_ns == T0 + 500_000_000  # the same again
    assert intake.frame_for(T0 + 1_000_000_000).sensor_ns == T0 + 1_000_000_000
    assert intake.counters["frames_skipped"] == 5 + 4  # frames 0-4 and 6-9: never decoded
    intake.finish()
    assert intake.counters["frames_unused"] == 20 - 11


def test_a_peek_gives_the_frame_a_window_will_take_and_takes_nothing() -> None:
    intake = CameraIntake(CameraPathConfig(enabled=True))
    assert intake.newest_ns is None and intake.peek(T0) is None
    for k in range(10):
        intake.push(frame(k))
    assert intake.newest_ns == T0 + 900_000_000
    for t in (T0 + 520_000_000, T0 + 540_000_000, T0 + 560_000_000, T0 + 2_000_000_000):
        before = Counter(intake.counters)
        peeked = intake.peek(t)
        assert intake.counters == before  # nothing counted, nothing released
        assert peeked is intake.frame_for(t)
    assert intake.peek(T0 + 540_000_000) is intake.frame_for(T0 + 540_000_000)  # the last one


def test_a_frame_is_decoded_at_the_reduced_size_and_its_boxes_are_in_original_pixels() -> None:
    det = GreyDetector()
    counters: Counter[str] = Counter()
    config = CameraPathConfig(enabled=True, score_threshold=0.0, decode_scale=2)
    got = detect(config, det, frame(5), counters)
    assert got is not None and got.t_ns == T0 + 500_000_000
    assert got.calibration == CAL and got.scale == 2
    (d,) = got.detections
    assert det.shapes == [(100, 160, 3)]
    assert d.box_xyxy == pytest.approx((0.0, 0.0, 160.0, 200.0), abs=2.0)
    assert d.score == pytest.approx(55 / 255, abs=0.02)
    assert counters == {"frames_detected": 1, "detections": 1}


def test_no_fresh_frame_undecodable_and_out_of_order_frames_are_counted() -> None:
    config = CameraPathConfig(enabled=True, max_frame_age_s=0.03)
    intake = CameraIntake(config)
    assert intake.frame_for(T0) is None
    intake.push(frame(0))
    damaged = frame(1, data=b"\xff\xd8 not a jpeg")
    intake.push(damaged)
    intake.push(frame(1))  # not newer than the last one
    assert intake.frame_for(T0 + 50_000_000) is None  # 50 ms from both: too old
    assert intake.frame_for(T0 + 100_000_000) is damaged
    assert intake.counters["windows_without_frame"] == 2
    assert intake.counters["frames_out_of_order"] == 1
    counters: Counter[str] = Counter()
    assert detect(config, GreyDetector(), damaged, counters) is None
    assert counters == {"frames_undecodable": 1}


def test_the_score_threshold_and_full_size_decoding() -> None:
    det = GreyDetector()
    config = CameraPathConfig(score_threshold=0.5, decode_scale=1)
    counters: Counter[str] = Counter()
    assert detect(config, det, frame(1), counters).detections == []  # grey 15: score 0.06
    kept = detect(config, det, frame(12, data=jpeg(200)), counters).detections
    assert len(kept) == 1 and kept[0].score > 0.5
    assert det.shapes == [(200, 320, 3), (200, 320, 3)]
    assert counters["detections"] == 1 and counters["frames_detected"] == 2


def test_frames_older_than_the_buffer_expire() -> None:
    intake = CameraIntake(CameraPathConfig(buffer_s=1.0))
    for k in range(30):
        intake.push(frame(k))
    assert intake.counters["frames_expired"] == 30 - 11
    assert intake.frame_for(T0) is None


def test_png_frames_decode_at_full_size() -> None:
    _, buf = cv2.imencode(".png", np.full((20, 30, 3), 7, np.uint8))
    f = CameraFrame(T0, T0, buf.tobytes(), "png", None)
    assert decode_frame(f, 2).shape == (20, 30, 3)
    assert decode_frame(CameraFrame(T0, T0, b"", "jpeg", None), 2) is None


def test_the_camera_section_of_the_config(tmp_path) -> None:
    cfg = parse_config("[camera]\nenabled = true\nthreads = 2\n[camera.association]\n"
                       "min_iou = 0.4\n")
    assert cfg.camera.enabled and cfg.camera.threads == 2
    assert cfg.camera.association.min_iou == 0.4
    assert parse_config(cfg.to_toml()) == cfg
    with pytest.raises(ConfigError, match="decode_scale"):
        parse_config("[camera]\ndecode_scale = 3\n")
    with pytest.raises(ConfigError, match=r"camera\.associaton"):
        parse_config("[camera.associaton]\nmin_iou = 0.4\n")
    with pytest.raises(InputError, match=r"nothing\.onnx"):
        resolve_model(str(tmp_path / "nothing.onnx"))
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    assert resolve_model(str(model)) == model


def test_auto_decode_scale_gives_the_detector_its_full_input_resolution() -> None:
    class Layout:
        input_hw = (80, 80)  # letterboxing 320 x 200 into 80 x 80 scales by 1/4

    det = GreyDetector()
    det.layout = Layout()
    (d,) = detect(CameraPathConfig(), det, frame(0, data=jpeg(200))).detections
    assert det.shapes == [(50, 80, 3)]
    assert d.box_xyxy == pytest.approx((0.0, 0.0, 160.0, 200.0), abs=4.0)
    Layout.input_hw = (640, 640)  # larger than the frames: decoded at full size
    detect(CameraPathConfig(), det, frame(5))
    assert det.shapes[-1] == (200, 320, 3)
