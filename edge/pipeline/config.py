"""The configuration file: one TOML file, one section per stage, every default in code.

``load_config`` rejects unknown keys by name (file and dotted key); ``EdgeConfig.to_toml`` is
the effective config written beside every output and embedded in every recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from edge.config import RecordingConfig, ReplayConfig, SiteConfig
from edge.daemon.config import DaemonConfig
from edge.fusion.config import FusionConfig
from edge.measure.config import MeasureConfig
from edge.mesh.config import MeshConfig
from edge.perception.ground import GroundConfig
from edge.perception.lidar_stems import LidarStemConfig
from edge.pipeline.camera import CameraPathConfig
from edge.pipeline.lidar import LidarConfig
from edge.tomlconf import from_mapping, load_toml, parse_toml, to_toml


@dataclass(frozen=True)
class PoseConfig:
    """``gnss_bias_fraction``: the share of the GNSS position variance treated as a bias common
    to every scan of one tree (GNSS errors drift over seconds; a stem is seen for seconds).
    ``angle_sigma_rad``: LiDAR beam angle noise, 1-sigma (VLP-16 divergence 3 mrad full width)."""

    gnss_bias_fraction: float = 1.0
    angle_sigma_rad: float = 0.0015


@dataclass(frozen=True)
class EdgeConfig:
    site: SiteConfig = field(default_factory=SiteConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    stems: LidarStemConfig = field(default_factory=LidarStemConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    camera: CameraPathConfig = field(default_factory=CameraPathConfig)

    def to_toml(self) -> str:
        return to_toml(self)


def load_config(path: str | Path | None) -> EdgeConfig:
    """The config in ``path`` over the defaults; ``None`` gives the defaults."""
    if path is None:
        return EdgeConfig()
    return from_mapping(EdgeConfig, load_toml(path), source=str(path))


def parse_config(text: str, source: str = "config.toml") -> EdgeConfig:
    return from_mapping(EdgeConfig, parse_toml(text, source), source=source)
