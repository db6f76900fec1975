"""A folder of camera frames, ``<t_ns>.jpg`` / ``<t_ns>.jpeg`` / ``<t_ns>.png``, as CameraFrame.

CONTRACT (``edge import --images DIR``): each file is one frame from the camera the rig's
``[camera]`` describes, named by the UTC nanoseconds of the middle of its exposure. Frames come out
sorted by that time with ``host_ns = sensor_ns = t_ns`` and the file's bytes untouched (JPEG stays
JPEG, PNG stays PNG, ``format`` ``"jpeg"`` or ``"png"`` from the file's content).

Bad input: an unreadable folder raises ImageFolderError. A file whose name is not a timestamp with
one of those extensions, a second file for the same timestamp, or a file that is not a readable
JPEG/PNG is skipped, counted in ``ImageFolder.skipped`` and logged with its reason, and the other
frames still come out. A frame whose size differs from the calibration's raises ImageSizeError
naming the file: the calibration would be wrong for every pixel of it. Only image headers are
parsed (Pillow); pixel data is neither decoded nor re-encoded.
"""

from __future__ import annotations

import io
import logging
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from drivers.messages import CameraCalibration, CameraFrame

log = logging.getLogger(__name__)

FRAME_NAME = re.compile(r"^(?P<t_ns>[0-9]+)\.(?P<ext>jpe?g|png)$", re.IGNORECASE)
"""``<t_ns>.<ext>``: t_ns decimal UTC nanoseconds since the epoch (int64), extension any case."""

INT64_MAX = 2**63 - 1
PIL_FORMATS = {"JPEG": "jpeg", "MPO": "jpeg", "PNG": "png"}
"""Pillow's format names for the two kinds of frame (MPO: a JPEG with extra frames, as some
cameras write)."""


class ImageImportError(Exception):
    """Base of the image-folder errors."""


class ImageFolderError(ImageImportError, OSError):
    """The folder does not exist, is not a folder, or cannot be listed."""


class ImageSizeError(ImageImportError, ValueError):
    """A frame's pixel size differs from the calibration's."""


@dataclass(frozen=True, slots=True)
class FrameFile:
    """One frame file found in the folder: its time (UTC ns) and path."""

    t_ns: int
    path: Path


class ImageFolder:
    """The frames of one folder. ``files`` (sorted by t_ns) is known after construction;
    ``skipped`` maps a skipped file's name to the reason and ``skip_counts`` counts the skips per
    kind of reason, both filled while listing and iterating."""

    def __init__(self, folder: str | Path, calibration: CameraCalibration | None = None) -> None:
        self.folder = Path(folder)
        self.calibration = calibration
        self.skipped: dict[str, str] = {}
        self.skip_counts: Counter[str] = Counter()
        self.files = self._list()

    def _skip(self, name: str, kind: str, detail: str = "") -> None:
        reason = f"{kind}: {detail}" if detail else kind
        self.skipped[name] = reason
        self.skip_counts[kind] += 1
        log.warning("images: skipped %s: %s", self.folder / name, reason)

    def _list(self) -> list[FrameFile]:
        try:
            entries = sorted(self.folder.iterdir())
        except FileNotFoundError as exc:
            raise ImageFolderError(f"{self.folder}: no such image folder") from exc
        except NotADirectoryError as exc:
            raise ImageFolderError(f"{self.folder}: not a folder of images") from exc
        except OSError as exc:
            raise ImageFolderError(f"{self.folder}: cannot list the image folder: {exc}") from exc
        by_time: dict[int, Path] = {}
        for path in entries:
            match = FRAME_NAME.match(path.name)
            if match is None:
                self._skip(path.name, "name is not <t_ns>.jpg, <t_ns>.jpeg or <t_ns>.png")
                continue
            if not path.is_file():
                self._skip(path.name, "not a regular file")
                continue
            t_ns = int(match["t_ns"])
            if t_ns > INT64_MAX:
                self._skip(path.name, "timestamp exceeds int64 nanoseconds")
                continue
            if t_ns in by_time:
                self._skip(path.name, "duplicate timestamp", f"same as {by_time[t_ns].name}")
                continue
            by_time[t_ns] = path
        return [FrameFile(t, by_time[t]) for t in sorted(by_time)]

    def _frame(self, item: FrameFile) -> CameraFrame | None:
        try:
            data = item.path.read_bytes()
        except OSError as exc:
            self._skip(item.path.name, "unreadable file", str(exc.strerror or exc))
            return None
        try:
            with Image.open(io.BytesIO(data)) as image:
                kind, size = image.format, image.size
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            self._skip(item.path.name, "not a readable JPEG or PNG image", str(exc))
            return None
        fmt = PIL_FORMATS.get(kind or "")
        if fmt is None:
            self._skip(item.path.name, "not a readable JPEG or PNG image", f"a {kind} image")
            return None
        cal = self.calibration
        if cal is not None and size != (cal.width, cal.height):
            raise ImageSizeError(
                f"{item.path}: image is {size[0]}x{size[1]} px but the camera calibration is "
                f"{cal.width}x{cal.height}; import frames of that camera at that size, or fix "
                "the rig's [camera] width/height"
            )
        return CameraFrame(item.t_ns, item.t_ns, data, fmt, cal)

    def __iter__(self) -> Iterator[CameraFrame]:
        for item in self.files:
            frame = self._frame(item)
            if frame is not None:
                yield frame
        if self.skip_counts:
            log.warning(
                "images: %s: skipped %d file(s): %s",
                self.folder,
                self.skip_counts.total(),
                "; ".join(f"{n} x {kind}" for kind, n in sorted(self.skip_counts.items())),
            )


def iter_image_frames(
    folder: str | Path, calibration: CameraCalibration | None = None
) -> Iterator[CameraFrame]:
    """The frames of ``folder`` in time order (module docstring); ``calibration`` (the rig's
    ``[camera]``) is attached to every frame and its size checked. Raises ImageFolderError at
    once for an unreadable folder, ImageSizeError at the first frame of another size. Use
    ImageFolder directly to read the skip counts."""
    return iter(ImageFolder(folder, calibration))
