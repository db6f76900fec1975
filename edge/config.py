"""Configuration sections of the base floor (site, recording, replay); defaults in code.

The whole configuration file, with every stage's section, is
:class:`edge.pipeline.config.EdgeConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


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
