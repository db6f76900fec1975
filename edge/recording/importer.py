"""Raw logs from elsewhere into one recording (``edge import``): a pcap of Velodyne traffic, an
NMEA text log, a raw Xbus byte stream, a folder of camera frames, and the rig.

Each source becomes raw messages through the drivers' own readers, and the sources are merged
in host-time order into the Recorder, so the result replays like a live recording. Logs without
receive stamps take their sensor time as host time: NMEA its UTC time (dated from RMC/ZDA, else
from the pcap's first capture), Xsens its UtcTime, or SampleTimeFine counted from a frame that
has both.
"""

from __future__ import annotations

import datetime as dt
import heapq
import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from drivers import nmea, pcap, xsens
from drivers.images import ImageFolder, ImageImportError
from drivers.messages import RawMessage
from edge.errors import InputError
from edge.recording.recorder import Recorder
from edge.rig import Rig

log = logging.getLogger(__name__)


@dataclass
class ImportSummary:
    messages: Counter[str] = field(default_factory=Counter)  # source -> messages written
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)  # source -> reason -> n


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc


def pcap_messages(path: Path, summary: ImportSummary) -> list[RawMessage]:
    stats = pcap.PcapStats()
    try:
        packets: list[RawMessage] = list(pcap.lidar_packets(path, stats=stats))
    except pcap.PcapError as exc:
        raise InputError(str(exc)) from exc
    packets.sort(key=lambda m: m.host_ns)
    counts = stats.as_dict()
    summary.skipped["pcap"] = {
        k: int(v) for k, v in counts.items() if v and k not in ("frames", "udp", "lidar")
    }
    return packets


def nmea_messages(path: Path, date: dt.date | None, summary: ImportSummary) -> list[RawMessage]:
    framer = nmea.NmeaFramer()
    try:
        sentences: list[RawMessage] = list(
            nmea.read_nmea_log(_read(path), date=date, framer=framer)
        )
    except nmea.NmeaTimeError as exc:
        raise InputError(f"{path}: {exc} (or import it together with a --pcap)") from exc
    summary.skipped["nmea"] = {k: v for k, v in framer.counters.items() if k != "sentences"}
    return sentences


def xsens_messages(path: Path, summary: ImportSummary) -> list[RawMessage]:
    framer = xsens.XbusFramer()
    try:
        frames: list[RawMessage] = list(xsens.read_xbus_log(_read(path), framer=framer))
    except xsens.XsensTimeError as exc:
        raise InputError(
            f"{path}: {exc}; or enable UtcTime and SampleTimeFine in the MTi's output"
        ) from exc
    frames.sort(key=lambda m: m.host_ns)
    summary.skipped["xsens"] = {k: v for k, v in framer.counters.items() if v and k != "frames"}
    return frames


def image_messages(folder: Path, rig: Rig | None, summary: ImportSummary) -> Iterator[RawMessage]:
    calibration = rig.camera.calibration() if rig is not None and rig.camera else None
    try:
        images = ImageFolder(folder, calibration)
        yield from images
    except ImageImportError as exc:
        raise InputError(str(exc)) from exc
    summary.skipped["images"] = dict(images.skip_counts)


def import_logs(
    out: Path,
    *,
    pcap_path: Path | None = None,
    nmea_path: Path | None = None,
    xsens_path: Path | None = None,
    images_dir: Path | None = None,
    rig: Rig | None = None,
    rig_toml: str | None = None,
    config_toml: str | None = None,
) -> ImportSummary:
    """Write one recording at ``out`` from the given logs; returns what was written/skipped."""
    summary = ImportSummary()
    sources: dict[str, Iterable[RawMessage]] = {}
    lidar = pcap_messages(pcap_path, summary) if pcap_path else []
    if lidar:
        sources["pcap"] = lidar
    if nmea_path:
        date = None
        if lidar:
            date = dt.datetime.fromtimestamp(lidar[0].host_ns / 1e9, tz=dt.UTC).date()
        sources["nmea"] = nmea_messages(nmea_path, date, summary)
    if xsens_path:
        sources["xsens"] = xsens_messages(xsens_path, summary)
    if images_dir:
        sources["images"] = image_messages(images_dir, rig, summary)
    if not sources:
        raise InputError(
            "nothing to import: give at least one of --pcap, --nmea, --xsens, --images"
        )
    tagged = [((m.host_ns, name, m) for m in msgs) for name, msgs in sources.items()]
    with Recorder(out, rig_toml=rig_toml, config_toml=config_toml) as recorder:
        for _, name, msg in heapq.merge(*tagged, key=lambda item: (item[0], item[1])):
            recorder.push(msg)
            summary.messages[name] += 1
    return summary
