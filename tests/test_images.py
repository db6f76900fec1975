"""Image-folder import: real JPEG and PNG files written with Pillow."""

from __future__ import annotations

import io
import logging
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from drivers.images import (
    ImageFolder,
    ImageFolderError,
    ImageSizeError,
    iter_image_frames,
)
from drivers.messages import CameraCalibration

CAL = CameraCalibration(64, 40, 50.0, 50.5, 31.5, 19.75, (0.01, -0.002, 0.0, 0.0, 0.0))
T0 = 1_765_000_000_000_000_000  # 2025-12-06, UTC ns


def _write(path: Path, fmt: str, size=(64, 40), shade: int = 0) -> bytes:
    out = io.BytesIO()
    image = Image.new("RGB", size, (shade % 256, 90, 200))
    image.putpixel((1, 1), (255, 255, 255))
    image.save(out, fmt, **({"quality": 92} if fmt == "JPEG" else {}))
    path.write_bytes(out.getvalue())
    return out.getvalue()


def test_frames_come_sorted_with_their_stamps_bytes_and_format(tmp_path: Path) -> None:
    written = {
        T0 + 300_000_000: _write(tmp_path / f"{T0 + 300_000_000}.jpg", "JPEG", shade=3),
        T0: _write(tmp_path / f"{T0}.png", "PNG", shade=1),
        T0 + 100_000_000: _write(tmp_path / f"{T0 + 100_000_000}.JPEG", "JPEG", shade=2),
        T0 + 200_000_000: _write(tmp_path / f"{T0 + 200_000_000}.jpeg", "JPEG", shade=4),
    }
    frames = list(iter_image_frames(tmp_path, CAL))
    assert [f.sensor_ns for f in frames] == sorted(written)
    assert all(f.host_ns == f.sensor_ns for f in frames)
    assert [f.data for f in frames] == [written[t] for t in sorted(written)]  # untouched bytes
    assert [f.format for f in frames] == ["png", "jpeg", "jpeg", "jpeg"]
    assert all(f.calibration is CAL for f in frames)
    assert frames[0].data.startswith(b"\x89PNG")


def test_other_names_are_skipped_counted_and_logged(tmp_path: Path, caplog) -> None:
    _write(tmp_path / f"{T0}.jpg", "JPEG")
    _write(tmp_path / f"{T0 + 1}.png", "PNG")
    _write(tmp_path / f"{T0 + 1}.jpg", "JPEG")  # same timestamp as the .png
    _write(tmp_path / "frame_0001.jpg", "JPEG")
    _write(tmp_path / f"{T0 + 2}.bmp", "BMP")
    _write(tmp_path / f"-{T0}.jpg", "JPEG")
    (tmp_path / "notes.txt").write_text("calibration by hand")
    (tmp_path / ".DS_Store").write_bytes(b"\x00\x01")
    (tmp_path / f"{T0 + 3}.jpg").mkdir()  # a folder with a frame's name
    _write(tmp_path / "99999999999999999999.jpg", "JPEG")  # 20 digits: beyond int64
    with caplog.at_level(logging.WARNING, logger="drivers.images"):
        folder = ImageFolder(tmp_path, CAL)
        frames = list(folder)
    assert [f.sensor_ns for f in frames] == [T0, T0 + 1]
    assert frames[1].format == "jpeg"  # <t>.jpg sorts before <t>.png: the first one is kept
    assert set(folder.skipped) == {
        f"{T0 + 1}.png",
        "frame_0001.jpg",
        f"{T0 + 2}.bmp",
        f"-{T0}.jpg",
        "notes.txt",
        ".DS_Store",
        f"{T0 + 3}.jpg",
        "99999999999999999999.jpg",
    }
    assert folder.skip_counts == {
        "name is not <t_ns>.jpg, <t_ns>.jpeg or <t_ns>.png": 5,
        "duplicate timestamp": 1,
        "not a regular file": 1,
        "timestamp exceeds int64 nanoseconds": 1,
    }
    messages = [r.getMessage() for r in caplog.records]
    assert sum("skipped" in m and "notes.txt" in m for m in messages) == 1
    assert any("skipped 8 file(s)" in m for m in messages)  # the summary


def test_a_corrupt_file_costs_that_frame_only(tmp_path: Path) -> None:
    _write(tmp_path / f"{T0}.jpg", "JPEG")
    (tmp_path / f"{T0 + 1}.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    (tmp_path / f"{T0 + 2}.png").write_bytes(b"")
    _write(tmp_path / f"{T0 + 3}.png", "PNG")
    folder = ImageFolder(tmp_path, CAL)
    frames = list(folder)
    assert [f.sensor_ns for f in frames] == [T0, T0 + 3]
    assert folder.skip_counts == {"not a readable JPEG or PNG image": 2}


def test_format_comes_from_the_content_not_the_extension(tmp_path: Path) -> None:
    data = _write(tmp_path / f"{T0}.jpg", "PNG")
    (frame,) = iter_image_frames(tmp_path, CAL)
    assert frame.format == "png" and frame.data == data


def test_size_mismatch_is_a_typed_error_naming_the_file(tmp_path: Path) -> None:
    _write(tmp_path / f"{T0}.jpg", "JPEG")
    _write(tmp_path / f"{T0 + 1}.png", "PNG", size=(40, 64))  # portrait: rotated camera?
    frames = iter_image_frames(tmp_path, CAL)
    assert next(frames).sensor_ns == T0
    with pytest.raises(ImageSizeError, match=rf"{T0 + 1}\.png.*40x64.*64x40"):
        next(frames)


def test_without_calibration_sizes_are_not_checked(tmp_path: Path) -> None:
    _write(tmp_path / f"{T0}.jpg", "JPEG", size=(20, 10))
    (frame,) = iter_image_frames(tmp_path)
    assert frame.calibration is None


def test_unreadable_folder_is_a_typed_error(tmp_path: Path) -> None:
    with pytest.raises(ImageFolderError, match="no such image folder"):
        iter_image_frames(tmp_path / "missing", CAL)  # raised at the call, not the first next()
    afile = tmp_path / "frames.zip"
    afile.write_bytes(b"PK")
    with pytest.raises(ImageFolderError, match="not a folder"):
        iter_image_frames(afile, CAL)
    assert issubclass(ImageFolderError, OSError)


def test_empty_folder_gives_no_frames(tmp_path: Path) -> None:
    assert list(iter_image_frames(tmp_path, CAL)) == []


@settings(max_examples=15, deadline=None)
@given(
    stamps=st.lists(st.integers(0, 2**63 - 1), min_size=1, max_size=6, unique=True),
    pngs=st.lists(st.booleans(), min_size=6, max_size=6),
)
def test_any_int64_stamps_come_out_exact_and_sorted(stamps: list[int], pngs: list[bool]) -> None:
    with tempfile.TemporaryDirectory() as folder:
        for t, png in zip(stamps, pngs, strict=False):
            _write(Path(folder) / f"{t}.{'png' if png else 'jpg'}", "PNG" if png else "JPEG")
        frames = list(iter_image_frames(folder, CAL))
    assert [f.sensor_ns for f in frames] == sorted(stamps)
    assert [f.host_ns for f in frames] == sorted(stamps)


def test_imported_frames_survive_a_recording_round_trip(tmp_path: Path) -> None:
    """What ``edge import --images`` does: frames into the Recorder, back out of the replay."""
    recording = pytest.importorskip("edge.recording", reason="edge.recording not importable")
    folder = tmp_path / "frames"
    folder.mkdir()
    _write(folder / f"{T0 + 50_000_000}.png", "PNG", shade=7)
    _write(folder / f"{T0}.jpg", "JPEG", shade=9)
    frames = list(iter_image_frames(folder, CAL))
    path = tmp_path / "rec.mcap"
    with recording.Recorder(path) as recorder:
        for frame in frames:
            recorder.push(frame)
    assert list(recording.iter_raw(path)) == frames  # stamps, bytes, format, calibration
