"""rig.toml: the sensor geometry of one vehicle (CONTRACT, "rig.toml"), as calibration data.

Frames: the base frame is REP-103 (x forward, y left, z up); ``xyz`` is a sensor's origin in the
base frame (m) and ``rpy_deg`` = [roll, pitch, yaw] means
R_base_sensor = Rz(yaw) Ry(pitch) Rx(roll), so that p_base = R p_sensor + xyz.
The camera's sensor frame is its optical frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from drivers.messages import CameraCalibration
from edge.tomlconf import from_mapping, load_toml, parse_toml, to_toml

Vec3 = tuple[float, float, float]

#: Datasheet 1-sigma range noise (m) per LiDAR model (VLP-16 and VLP-32C: +/- 3 cm typical;
#: HDL-32E: +/- 2 cm).
DATASHEET_RANGE_SIGMA_M = {"VLP-16": 0.03, "VLP-32C": 0.03, "HDL-32E": 0.02}


def rotation_rpy_deg(rpy_deg: Vec3) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for ``rpy_deg`` = [roll, pitch, yaw] in degrees."""
    r, p, y = np.radians(rpy_deg)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass(frozen=True)
class Mount:
    """A sensor's pose in the base frame."""

    xyz: Vec3
    rpy_deg: Vec3

    def rotation(self) -> np.ndarray:
        return rotation_rpy_deg(self.rpy_deg)


@dataclass(frozen=True)
class LidarRig(Mount):
    model: Literal["VLP-16", "VLP-32C", "HDL-32E"] = "VLP-16"
    range_sigma_m: float | None = None
    sigma_xyz_m: Vec3 = (0.01, 0.01, 0.01)
    sigma_rpy_deg: Vec3 = (0.1, 0.1, 0.2)

    @property
    def effective_range_sigma_m(self) -> float:
        """The configured range sigma, else the model's datasheet value."""
        if self.range_sigma_m is not None:
            return self.range_sigma_m
        return DATASHEET_RANGE_SIGMA_M[self.model]


@dataclass(frozen=True)
class GnssRig:
    xyz: Vec3
    heading_sigma_deg: float = 0.2
    time_offset_s: float = 0.0
    #: taken off every GNSS heading (deg; report.json ``heading_check`` estimates what is left)
    heading_offset_deg: float = 0.0


@dataclass(frozen=True)
class ImuRig(Mount):
    pass


@dataclass(frozen=True)
class CameraRig(Mount):
    width: int = 1280
    height: int = 800
    fx: float = 800.0
    fy: float = 800.0
    cx: float = 640.0
    cy: float = 400.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def calibration(self) -> CameraCalibration:
        return CameraCalibration(
            self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.dist
        )


@dataclass(frozen=True)
class Rig:
    lidar: LidarRig
    gnss: GnssRig | None = None
    imu: ImuRig | None = None
    camera: CameraRig | None = None

    def to_toml(self) -> str:
        return to_toml(self)


def parse_rig(text: str, source: str = "rig.toml") -> Rig:
    """Parse rig.toml text; unknown or missing required keys raise ConfigError naming ``source``."""
    return from_mapping(Rig, parse_toml(text, source), source=source)


def load_rig(path: str | Path) -> Rig:
    return from_mapping(Rig, load_toml(path), source=str(path))
