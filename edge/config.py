"""The runtime configuration: one TOML file, every default here in code.

Each later stage adds its own section dataclass to :class:`EdgeConfig`. ``load_config`` rejects
unknown keys by name; ``EdgeConfig.to_toml`` gives the effective config that is written beside
every output and embedded in every recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from edge.tomlconf import from_mapping, load_toml, parse_toml, to_toml


@dataclass(frozen=True)
class SiteConfig:
    """The site frame: ENU tangent plane at ``origin`` = (lat deg, lon deg, ellipsoidal h m);
    ``None`` means the first valid GNSS fix."""

    name: str = "site"
    origin: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class RecordingConfig:
    """How raw streams are written to MCAP.

    A chunk is closed and handed to the OS once it spans ``chunk_seconds`` of log time or holds
    ``chunk_bytes`` of uncompressed data, so a recorder killed with SIGKILL loses at most about
    ``chunk_seconds`` of data. ``fsync`` additionally forces each chunk to disk (power loss).
    """

    chunk_seconds: float = 1.0
    chunk_bytes: int = 4 * 1024 * 1024
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    fsync: bool = False


@dataclass(frozen=True)
class ReplayConfig:
    """How recordings are read back.

    Messages are merged in log-time order through a reorder buffer of ``reorder_window_s``
    seconds (live recordings interleave threads); a message later than that is still delivered,
    and counted as late.

    ``topics`` is the topic map for recordings from elsewhere (rosbag2): topic -> stream kind
    (``lidar``, ``camera``, ``camera_info``, ``nmea``, ``xbus``). Empty: every topic whose type
    edge knows is replayed, the rest listed as skipped.
    """

    reorder_window_s: float = 2.0
    topics: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class EdgeConfig:
    site: SiteConfig = field(default_factory=SiteConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)

    def to_toml(self) -> str:
        return to_toml(self)


def load_config(path: str | Path | None) -> EdgeConfig:
    """The config in ``path`` over the defaults; ``None`` gives the defaults."""
    if path is None:
        return EdgeConfig()
    return from_mapping(EdgeConfig, load_toml(path), source=str(path))


def parse_config(text: str, source: str = "config.toml") -> EdgeConfig:
    return from_mapping(EdgeConfig, parse_toml(text, source), source=source)
