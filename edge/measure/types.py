"""The observation interface between measurement (edge.measure) and fusion (edge.fusion).

Frames: site ENU metres (east, north, up). Time: int64 nanoseconds since the Unix epoch, UTC.
Units: metres for positions, centimetres for DBH; every sigma is 1-sigma; covariances in m^2 /
cm^2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edge.measure.errors import MeasureError

__all__ = ["Occluders", "Rejection", "StemObservation", "StemPoints"]


@dataclass(frozen=True)
class Occluders:
    """Points in front of a stem that are not its candidate's (edge.perception.occluders): site
    EN ``xy`` (M, 2) m, the beam ``elevation_rad`` (M,) each was fired at (seen from its firing
    position) and its ``sweep`` (M,) int within the window. Each hides the ring of its own sweep
    and laser only."""

    xy: np.ndarray
    elevation_rad: np.ndarray
    sweep: np.ndarray


@dataclass(frozen=True)
class StemPoints:
    """One stem candidate seen in one scan: its LiDAR points near breast height and context.

    Frame: site ENU metres (east, north, up), already deskewed and geo-referenced.
    """

    t_ns: int  # the scan's mid time, int64 ns UTC
    xyz: np.ndarray  # (N, 3) float64 candidate points (a band around 1.3 m and more)
    sensor_xyz: np.ndarray  # (N, 3) float64 LiDAR origin at each point's firing (site ENU)
    ground_z: float | None  # local ground height near the stem if already known (m), else None
    pose_cov_en: np.ndarray  # (2, 2) covariance (m^2) of the LiDAR's horizontal position
    pose_bias_cov_en: np.ndarray  # (2, 2) the part of pose_cov_en that is a slowly varying bias
    #   (RTK-float drift): correlated across all scans of this tree, fusion must not average it down
    heading_sigma_rad: float  # heading 1-sigma
    range_sigma_m: float  # LiDAR range noise 1-sigma (datasheet / rig)
    angle_sigma_rad: float  # LiDAR beam angle noise (divergence/encoder), 1-sigma
    extrinsic_sigma_xyz_m: tuple[float, float, float]  # LiDAR extrinsic calibration sigmas (rig)
    extrinsic_sigma_rpy_rad: tuple[float, float, float]
    seg_uncertainty: float  # 0..1, 1 - IoU of detection mask vs selected cluster (0: LiDAR-only)
    detection_score: float  # detector score, 1.0 for LiDAR-only
    box_size_px: float | None  # detector box height in px, None for LiDAR-only
    source: str  # "camera" | "lidar"
    sweep: np.ndarray | None = None  # (N,) int: which LiDAR sweep (rotation) of the window each
    #   point came from; rings and silhouettes are per sweep, since the sensor moves between them
    lean: tuple[float, float] = (0.0, 0.0)  # the stem finder's lean (dx/dz, dy/dz): the fits'
    #   lean prior is centred there
    cluttered: bool = False  # the finder split the stem out of foliage touching it (budget
    #   stage "clutter")
    occluders: Occluders | None = None  # the window's other points in front of the stem: the
    #   extreme points' occluders beyond the candidate's own

    def finite_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz, sensor_xyz, sweep) as float64 / int64 arrays, the rows with a non-finite
        coordinate left out. Raises MeasureError for malformed shapes."""
        xyz = np.asarray(self.xyz, dtype=np.float64)
        sensor = np.asarray(self.sensor_xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or sensor.shape != xyz.shape:
            raise MeasureError(f"StemPoints.xyz and sensor_xyz must both be (N, 3), got "
                               f"{xyz.shape} and {sensor.shape}")
        if self.sweep is None:
            sweep = np.zeros(len(xyz), dtype=np.int64)
        else:
            sweep = np.asarray(self.sweep).astype(np.int64, copy=False).reshape(-1)
            if sweep.shape != (len(xyz),):
                raise MeasureError(
                    f"StemPoints.sweep must be (N,) = ({len(xyz)},), got {sweep.shape}")
        good = np.all(np.isfinite(xyz), axis=1) & np.all(np.isfinite(sensor), axis=1)
        return xyz[good], sensor[good], sweep[good]


@dataclass(frozen=True)
class StemObservation:
    """One measurement of one stem at breast height from one scan.

    Its uncertainty is split into a part that is independent between scans (noise) and a part that
    is common to every scan of the same tree (systematic: shape of the stem, pose bias,
    calibration). Units: metres for positions, centimetres for DBH; every sigma is 1-sigma;
    covariances in m^2 / cm^2.
    """

    t_ns: int
    east_m: float  # stem centre at 1.3 m above ground, site ENU
    north_m: float
    cov_en_random: np.ndarray  # (2, 2) m^2, independent between scans
    cov_en_systematic: np.ndarray  # (2, 2) m^2, common to all scans of this tree
    dbh_cm: float
    sigma_dbh_random_cm: float
    sigma_dbh_systematic_cm: float
    ground_z: float  # ground height used (m)
    n_points: int
    arc_deg: float  # angular coverage of the fitted arc seen from the centre
    range_m: float  # mean range from the sensor
    based_on: str  # which candidates were reconciled, e.g. "circle+extreme+slices"
    budget: dict[str, float] = field(default_factory=dict)
    """Per-stage DBH sigma contributions (cm): lidar, extrinsic, segmentation, pose, fit, shape,
    correction; their sum in quadrature equals sigma_dbh_cm."""
    position_budget: dict[str, float] = field(default_factory=dict)
    """Per-stage position sigma contributions (m, sqrt of half the trace of that stage's 2x2
    covariance), same stage names; sum in quadrature = sqrt(trace(cov_en) / 2)."""
    features: dict[str, float] = field(default_factory=dict)
    """Observation features for the residual model (arc, n, range, residual rms, view angle...)."""
    source: str = "lidar"  # "camera" | "lidar"
    view_azimuth_rad: float = 0.0
    """Direction of the line of sight, sensor to stem centre (rad, from north towards east)."""
    sigma_dbh_outline_cm: tuple[float, ...] = ()
    """The outline harmonics' share of sigma_dbh_systematic_cm (cm, one per harmonic k of
    edge.measure.uncertainty.SHAPE_HARMONICS; empty: none). Harmonic k's error goes as
    cos(k (view_azimuth_rad - phase)): common to readings from one direction, averaged by
    readings from around the stem (edge.fusion.floor)."""

    @property
    def cov_en(self) -> np.ndarray:
        """Total (2, 2) horizontal position covariance, m^2: random + systematic."""
        return np.asarray(self.cov_en_random) + np.asarray(self.cov_en_systematic)

    @property
    def sigma_dbh_cm(self) -> float:
        """Total DBH 1-sigma, cm: sqrt(random^2 + systematic^2)."""
        return float(np.hypot(self.sigma_dbh_random_cm, self.sigma_dbh_systematic_cm))


@dataclass(frozen=True)
class Rejection:
    """A stem candidate that did not give an observation, and why.

    reason is one of the gate names documented in edge.measure.gates (e.g. "too_few_points",
    "arc_coverage", "sector_occupancy", "inner_circle", "radius_plausibility", "slice_agreement",
    "no_ground", "fit_failed").
    """

    reason: str
    detail: str = ""
