"""OAK calibration -> CONTRACT's OpenCV pinhole model, checked against hand-computed values and
against depthai's own ``getCameraIntrinsics`` / ``ImgTransformation`` (no device needed)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drivers.oak_calibration import (
    OakCalibrationError,
    calibration_from_handler,
    calibration_from_intrinsics,
    calibration_from_transformation,
    reduce_distortion,
    scale_intrinsics,
)

dai = pytest.importorskip("depthai", reason="depthai (the 'oak' extra) is not installed")
cv2 = pytest.importorskip("cv2", reason="opencv-python-headless is not installed")

CAM_A = dai.CameraBoardSocket.CAM_A

# Exactly representable in float32 (the EEPROM stores float32), so they round-trip bit for bit.
RGB_K_1080P = [[1485.0, 0.0, 957.5], [0.0, 1486.25, 541.75], [0.0, 0.0, 1.0]]
PLUMB_BOB = [-0.125, 0.0625, 0.0009765625, -0.00048828125, -0.03125] + [0.0] * 9
# The rational model OAK factory calibrations use: large numerator and denominator terms that
# nearly cancel (k1 ~ 9, k4 ~ 9), a few pixels of net barrel distortion at the corners.
RATIONAL = [9.5, -101.5, 0.0008, 0.002, 400.0, 9.25, -100.0, 393.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _extrinsics(to_socket: int, tx_cm: float) -> dict:
    return {
        "lengthUnit": 1,
        "rotationMatrix": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "specTranslation": {"x": tx_cm, "y": 0.0, "z": 0.0},
        "toCameraSocket": to_socket,
        "toDeviceId": "",
        "translation": {"x": tx_cm, "y": 0.0, "z": 0.0},
    }


def _camera(width: int, height: int, k: list, dist: list, hfov: float, ext: dict, model=0) -> dict:
    return {
        "cameraType": model,
        "distortionCoeff": dist,
        "extrinsics": ext,
        "height": height,
        "intrinsicMatrix": k,
        "lensPosition": 135 if width > 1280 else 0,
        "specHfovDeg": hfov,
        "width": width,
    }


def oak_d_eeprom(rgb_size=(1920, 1080), rgb_k=RGB_K_1080P, rgb_dist=PLUMB_BOB, rgb_model=0):
    """An OAK-D (DM9098) EEPROM dump as ``eepromToJsonFile`` writes it: RGB IMX378 on CAM_A,
    stereo OV9282 pair on CAM_B/CAM_C at 1280x800."""
    mono_k = [[797.5, 0.0, 652.25], [0.0, 797.75, 404.5], [0.0, 0.0, 1.0]]
    mono_d = [-4.5, 14.75, 0.0005, -0.0004, -14.0, -4.5, 14.5, -13.75, 0, 0, 0, 0, 0, 0]
    no_ext = _extrinsics(-1, 0.0)
    return {
        "batchName": "",
        "batchTime": 1652268000,
        "boardConf": "IR-C00M00-00",
        "boardCustom": "",
        "boardName": "DM9098",
        "boardOptions": 0,
        "boardRev": "R3M2E3",
        "cameraData": [
            [0, _camera(*rgb_size, rgb_k, rgb_dist, 68.7938, no_ext, rgb_model)],
            [1, _camera(1280, 800, mono_k, mono_d, 71.86, _extrinsics(2, -7.5))],
            [2, _camera(1280, 800, mono_k, mono_d, 71.86, _extrinsics(0, 3.75))],
        ],
        "deviceName": "",
        "hardwareConf": "F1-FV00-BC001",
        "housingExtrinsics": no_ext,
        "imuExtrinsics": _extrinsics(2, 0.0),
        "miscellaneousData": [],
        "productName": "OAK-D",
        "stereoEnableDistortionCorrection": False,
        "stereoRectificationData": {
            "leftCameraSocket": 1,
            "rectifiedRotationLeft": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "rectifiedRotationRight": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "rightCameraSocket": 2,
        },
        "stereoUseSpecTranslation": True,
        "version": 7,
        "verticalCameraSocket": -1,
    }


def handler_from_file(tmp_path: Path, eeprom: dict) -> object:
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(eeprom))
    return dai.CalibrationHandler(str(path))


def test_1080p_calibration_scaled_to_1280x800_matches_hand_computation(tmp_path: Path) -> None:
    handler = handler_from_file(tmp_path, oak_d_eeprom())
    cal = calibration_from_handler(handler, CAM_A, 1280, 800)
    # s = max(1280/1920, 800/1080) = 20/27; the scaled image is 1422.2 x 800, cropped in x by
    # (1920*20/27 - 1280)/2 = 71.11 px on each side.
    assert (cal.width, cal.height) == (1280, 800)
    assert cal.fx == pytest.approx(1485.0 * 20 / 27, abs=1e-9)  # 1100.0
    assert cal.fy == pytest.approx(1486.25 * 20 / 27, abs=1e-9)  # 1100.9259
    assert cal.cx == pytest.approx(957.5 * 20 / 27 - 1920 / 27, abs=1e-9)  # 638.1481
    assert cal.cy == pytest.approx(541.75 * 20 / 27, abs=1e-9)  # 401.2963: no crop in y
    assert cal.fx == pytest.approx(1100.0, abs=1e-9)
    assert cal.dist == tuple(PLUMB_BOB[:5])  # no higher-order terms: kept bit for bit
    assert cal.frame_id == "camera_optical"


def test_4056x3040_calibration_crops_vertically_for_1280x800(tmp_path: Path) -> None:
    k = [[3090.0, 0.0, 2035.5], [0.0, 3091.0, 1510.25], [0.0, 0.0, 1.0]]
    handler = handler_from_file(tmp_path, oak_d_eeprom(rgb_size=(4056, 3040), rgb_k=k))
    cal = calibration_from_handler(handler, CAM_A, 1280, 800)
    s = 1280 / 4056  # > 800/3040: x fits, the 959.4 px tall scaled image loses 79.7 px top/bottom
    assert cal.fx == pytest.approx(3090.0 * s, abs=1e-9)
    assert cal.fy == pytest.approx(3091.0 * s, abs=1e-9)
    assert cal.cx == pytest.approx(2035.5 * s, abs=1e-9)
    assert cal.cy == pytest.approx(1510.25 * s - (3040 * s - 800) / 2, abs=1e-9)


def test_4_3_output_of_a_16_9_calibration_follows_depthai_sensor_rule(tmp_path: Path) -> None:
    handler = handler_from_file(tmp_path, oak_d_eeprom())
    cal = calibration_from_handler(handler, CAM_A, 640, 480)
    # depthai: s = 640/1920 = 1/3 (fit the width), the 360 px tall scaled 1080p image sits in the
    # middle of the 480 px output, which shows more of the 4:3 sensor above and below it.
    assert cal.fx == pytest.approx(1485.0 / 3, abs=1e-9)
    assert cal.fy == pytest.approx(1486.25 / 3, abs=1e-9)
    assert cal.cx == pytest.approx(957.5 / 3, abs=1e-9)
    assert cal.cy == pytest.approx(541.75 / 3 + 60.0, abs=1e-9)


def _depthai_skips_the_x_crop(wc: int, hc: int, w: int, h: int) -> bool:
    """depthai 3.12's float32 ``if (s Hc > H) crop y; else if (s Wc > W) crop x``: when ``s Hc``
    rounds above ``H`` it crops y by ~0 and never crops x (a depthai bug, not our rule)."""
    f = np.float32
    if f(w) / f(h) <= f(1.34) and f(1.5) < f(wc) / f(hc) <= f(1.778):
        return False
    s = f(h) / f(hc)
    if s * f(wc) < f(w):
        s = f(w) / f(wc)
    return bool(s * f(hc) > f(h)) and bool(s * f(wc) > f(w))


@settings(max_examples=40, deadline=None)
@given(
    calibrated=st.sampled_from([(1920, 1080), (4056, 3040), (3840, 2160), (1280, 800)]),
    out_w=st.integers(160, 2000).map(lambda v: 2 * (v // 2)),
    out_h=st.integers(120, 1600).map(lambda v: 2 * (v // 2)),
    f=st.floats(300, 4000),
    dcx=st.floats(-40, 40),
    dcy=st.floats(-40, 40),
)
def test_intrinsics_rule_agrees_with_depthai_get_camera_intrinsics(
    calibrated: tuple[int, int], out_w: int, out_h: int, f: float, dcx: float, dcy: float
) -> None:
    wc, hc = calibrated
    assume(not _depthai_skips_the_x_crop(wc, hc, out_w, out_h))
    k32 = np.float32([[f, 0, wc / 2 + dcx], [0, f * 1.001, hc / 2 + dcy], [0, 0, 1]]).astype(
        float
    )  # what the EEPROM holds
    eeprom = dai.EepromData()
    info = dai.CameraInfo()
    info.width, info.height, info.intrinsicMatrix = wc, hc, k32.tolist()
    info.distortionCoeff = [0.0] * 14
    data = eeprom.cameraData
    data[CAM_A] = info
    eeprom.cameraData = data
    handler = dai.CalibrationHandler(eeprom)
    theirs = np.array(handler.getCameraIntrinsics(CAM_A, out_w, out_h))  # float32 inside
    ours = calibration_from_handler(handler, CAM_A, out_w, out_h)
    tol = 2e-6 * max(f, wc)  # float32 rounding of depthai's arithmetic
    assert ours.fx == pytest.approx(theirs[0, 0], abs=tol)
    assert ours.fy == pytest.approx(theirs[1, 1], abs=tol)
    assert ours.cx == pytest.approx(theirs[0, 2], abs=tol)
    assert ours.cy == pytest.approx(theirs[1, 2], abs=tol)


def test_device_transformation_of_the_same_crop_gives_the_same_calibration(tmp_path) -> None:
    handler = handler_from_file(tmp_path, oak_d_eeprom())
    expected = calibration_from_handler(handler, CAM_A, 1280, 800)
    # What depthai v3 attaches to a frame: the calibrated image, scaled, then cropped centred.
    s = 800 / 1080
    transformation = dai.ImgTransformation(
        1920, 1080, RGB_K_1080P, dai.CameraModel.Perspective, PLUMB_BOB
    )
    transformation.addScale(s, s)
    transformation.addCrop(round((1920 * s - 1280) / 2), 0, 1280, 800)
    got = calibration_from_transformation(transformation)
    assert got is not None
    assert (got.width, got.height) == (1280, 800)
    # addCrop takes whole pixels: 71 instead of 71.11, hence the 0.12 px tolerance on cx.
    assert got.fx == pytest.approx(expected.fx, abs=1e-3)
    assert got.fy == pytest.approx(expected.fy, abs=1e-3)
    assert got.cx == pytest.approx(expected.cx, abs=0.12)
    assert got.cy == pytest.approx(expected.cy, abs=1e-3)
    assert got.dist == pytest.approx(expected.dist, abs=1e-9)


def test_transformation_without_intrinsics_gives_none() -> None:
    assert calibration_from_transformation(dai.EncodedFrame().getTransformation()) is None


def _project(points: np.ndarray, cal, coefficients) -> np.ndarray:
    k = np.array([[cal.fx, 0, cal.cx], [0, cal.fy, cal.cy], [0, 0, 1]])
    out, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k, np.asarray(coefficients))
    return out.reshape(-1, 2)


def test_rational_model_is_refitted_and_warned(tmp_path: Path, caplog) -> None:
    handler = handler_from_file(tmp_path, oak_d_eeprom(rgb_dist=RATIONAL))
    stored = handler.getDistortionCoefficients(CAM_A)
    with caplog.at_level(logging.WARNING, logger="drivers.oak_calibration"):
        cal = calibration_from_handler(handler, CAM_A, 1280, 800)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "OAK CAM_A" in warnings[0]
    assert all(f"{name}=" in warnings[0] for name in ("k4", "k5", "k6"))
    assert "max error" in warnings[0]

    # Rays whose full-model image lands inside the 1280x800 output: the refitted five must put
    # them within a pixel of where the device's 14-term model puts them.
    rng = np.random.default_rng(7)
    rays = np.column_stack([rng.uniform(-0.62, 0.62, 4000), rng.uniform(-0.38, 0.38, 4000)])
    rays = np.column_stack([rays, np.ones(len(rays))])
    full = _project(rays, cal, stored)
    inside = (full[:, 0] >= 0) & (full[:, 0] <= 1279) & (full[:, 1] >= 0) & (full[:, 1] <= 799)
    assert inside.sum() > 2000
    fitted = _project(rays[inside], cal, cal.dist)
    error = np.hypot(*(fitted - full[inside]).T).max()
    reported = reduce_distortion(stored, (cal.fx, cal.fy, cal.cx, cal.cy), (1280, 800))
    assert reported.dist == cal.dist
    assert reported.max_error_px < 0.6  # sub-pixel: the refit is usable
    assert error <= reported.max_error_px + 0.05  # and the reported figure is honest
    truncated = _project(rays[inside], cal, stored[:5])
    assert np.hypot(*(truncated - full[inside]).T).max() > 100.0  # why truncation is not used


def test_reduce_distortion_reports_exact_and_dropped_terms() -> None:
    intrinsics = (1100.0, 1100.0, 640.0, 400.0)
    exact = reduce_distortion(PLUMB_BOB[:5], intrinsics, (1280, 800))
    assert exact.exact and exact.max_error_px == 0.0 and exact.dropped == {}
    assert exact.dist == tuple(PLUMB_BOB[:5])
    reduced = reduce_distortion(RATIONAL, intrinsics, (1280, 800))
    assert not reduced.exact
    assert set(reduced.dropped) == {"k4", "k5", "k6"}
    assert 0.0 < reduced.max_error_px < 0.6
    assert reduced.coverage == 1.0
    # A thin-prism term alone is also not representable and is refitted, not silently dropped.
    prism = reduce_distortion([0.0] * 8 + [0.002], intrinsics, (1280, 800))
    assert set(prism.dropped) == {"s1"} and not prism.exact
    with pytest.raises(OakCalibrationError):
        reduce_distortion([0.0] * 15, intrinsics, (1280, 800))
    with pytest.raises(OakCalibrationError):
        reduce_distortion([float("nan")], intrinsics, (1280, 800))


def test_non_perspective_model_is_a_typed_error(tmp_path: Path) -> None:
    fisheye = oak_d_eeprom(rgb_dist=[0.1, -0.02, 0.003, -0.0004] + [0.0] * 10, rgb_model=1)
    handler = handler_from_file(tmp_path, fisheye)
    with pytest.raises(OakCalibrationError, match="Fisheye"):
        calibration_from_handler(handler, CAM_A, 1280, 800)


def test_socket_without_calibration_is_a_typed_error(tmp_path: Path) -> None:
    handler = handler_from_file(tmp_path, oak_d_eeprom())
    with pytest.raises(OakCalibrationError, match="CAM_D"):
        calibration_from_handler(handler, dai.CameraBoardSocket.CAM_D, 1280, 800)


def test_bad_sizes_and_matrices_are_typed_errors() -> None:
    with pytest.raises(OakCalibrationError):
        scale_intrinsics(RGB_K_1080P, (1920, 1080), (0, 800))
    with pytest.raises(OakCalibrationError):
        calibration_from_intrinsics([[1.0, 0.0], [0.0, 1.0]], (1920, 1080), (1280, 800))
    with pytest.raises(OakCalibrationError):
        calibration_from_intrinsics(
            [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], (1920, 1080), (1280, 800)
        )
