"""A window's stem candidates and their measurement: the pure part of the pipeline's step per
LiDAR window, from the window's points (near the ground's stem heights, each with its ground
height) and the camera frame's detections to the measured observations.

``run_window`` is what the pipeline runs for each window: in-process, or in a worker process
(edge.pipeline.window_pool) while the pipeline's own process reads, decodes and deskews the next
windows. It depends only on its ``WindowJob`` and the run's ``WindowSettings``, so both places
give the same result bit for bit. A window with a camera frame has it decoded and detected here
first (``with_detections``; the settings carry the detector), so the detector runs beside the
LiDAR path too.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from edge.measure.config import MeasureConfig
from edge.measure.occlusion import beam_elevation
from edge.measure.stem import measure_stem
from edge.measure.types import Occluders, Rejection, StemObservation, StemPoints
from edge.measure.uncertainty import psd
from edge.perception.association import AssociationConfig, CameraCandidate, associate
from edge.perception.camera_merge import lidar_outside_camera
from edge.perception.detection import Detection
from edge.perception.lidar_stems import LidarStemConfig, find_stems
from edge.perception.occluders import FrontPoints
from edge.perception.projection import CameraView

if TYPE_CHECKING:
    from drivers.messages import CameraFrame
    from edge.pipeline.camera import FrameDetections, FrameDetector

Result = StemObservation | Rejection


@dataclass(frozen=True)
class WindowSettings:
    """What every window of a run is processed with: the stem finder's, the association's and
    the measurement's configs, and the LiDAR's noise terms (from the rig: range sigma m, beam
    angle sigma rad, extrinsic sigmas m / rad) that each candidate carries into its budget;
    ``gnss_bias_fraction``: the share of the pose covariance treated as a common bias;
    ``camera``: the camera path's frame detector (None: the camera path is off)."""

    stems: LidarStemConfig
    association: AssociationConfig
    keep_lidar_in_view: bool
    measure: MeasureConfig
    range_sigma_m: float
    angle_sigma_rad: float
    extrinsic_sigma_xyz_m: tuple[float, float, float]
    extrinsic_sigma_rpy_rad: tuple[float, float, float]
    gnss_bias_fraction: float
    camera: FrameDetector | None = None

    def height_span_m(self) -> tuple[float, float]:
        """(low, high) m above the ground: every band and column the finder and the
        association select points from lies within it."""
        s, a = self.stems, self.association
        return (min(s.band_low_m, s.column_low_m, a.band_low_m, a.column_low_m),
                max(s.band_high_m, s.column_high_m, a.band_high_m, a.column_high_m))


@dataclass(frozen=True)
class WindowJob:
    """One window: its points near the stem heights (site ENU m, (N, 3)), the LiDAR origin at
    each point's firing (N, 3), each point's sweep within the window (N,) and the ground under
    it (N,) m; the base pose's horizontal covariance (2, 2) m^2 and heading sigma (rad) at the
    window's mid time ``t_mid_ns``; and, where the window has a camera frame with a pose, the
    camera's view and either the encoded ``frame`` (detected by ``with_detections``) or its
    detections (boxes in original pixels, masks at 1/``mask_scale``). ``part`` (k, n): measure
    only the k-th of n consecutive parts of the window's candidates (every part finds them all;
    ``merge_parts`` joins the parts' results). ``pose_jitter_m``: the window's GNSS jitter
    (edge.pipeline.lidar.Window), booked as random instead of as part of the common bias.
    ``range_sigma_m``: the LiDAR range sigma (m) the window is measured with
    (edge.pipeline.lidar_noise; None: the settings', the rig's)."""

    t_mid_ns: int
    xyz: np.ndarray
    sensor_xyz: np.ndarray
    sweep: np.ndarray
    ground_z: np.ndarray
    pose_cov_en: np.ndarray
    heading_sigma_rad: float
    view: CameraView | None = None
    frame: CameraFrame | None = None
    detections: list[Detection] = field(default_factory=list)
    mask_scale: int = 1
    part: tuple[int, int] = (0, 1)
    pose_jitter_m: float = 0.0
    range_sigma_m: float | None = None


@dataclass
class WindowResult:
    """What a window gives: its counts and rejections by reason (the stem finder's, the
    association's, then the measurement's), the measurement results in candidate order, the
    GNSS bias covariance its observations share (None: the window had no candidates), the
    seconds of each part (``camera_decode``, ``camera_detect``, ``stems``, ``association``,
    ``occluders``, ``measure``) and the camera detection's counts (the camera intake's:
    ``frames_detected``, ``detections``, ``frames_undecodable``)."""

    counters: Counter[str]
    rejections: Counter[str]
    results: list[Result]
    bias_cov: np.ndarray | None
    seconds: Counter[str]
    camera: Counter[str] = field(default_factory=Counter)


def run_window(job: WindowJob, settings: WindowSettings) -> WindowResult:
    """The window's stem candidates (LiDAR finder, camera association with its frame's
    detections), measured."""
    counters: Counter[str] = Counter()
    rejections: Counter[str] = Counter()
    seconds: Counter[str] = Counter()
    camera: Counter[str] = Counter()
    job = with_detections(job, settings, camera, seconds)
    points = stem_points(job, settings, counters, rejections, seconds)
    if not points:
        return WindowResult(counters, rejections, [], None, seconds, camera)
    start = time.perf_counter()
    results = [measure_stem(p, settings.measure) for p in points[part_of(len(points), job.part)]]
    seconds["measure"] += time.perf_counter() - start
    return WindowResult(counters, rejections, results, points[0].pose_bias_cov_en, seconds,
                        camera)


def part_of(n: int, part: tuple[int, int]) -> slice:
    """The candidates (of ``n``) that the k-th of ``part`` = (k, parts) measures
    (WindowJob.part): consecutive, every candidate in one part."""
    k, parts = part
    return slice(n * k // parts, n * (k + 1) // parts)


def with_detections(job: WindowJob, settings: WindowSettings, camera: Counter[str],
                    seconds: Counter[str]) -> WindowJob:
    """``job`` with its frame's detections in place of the frame (decoded and detected here by
    ``settings.camera``; counts into ``camera``, seconds into ``seconds``); an undecodable
    frame leaves the window to the LiDAR-only finder. A job without a frame is returned as
    it is."""
    if job.frame is None:
        return job
    assert settings.camera is not None  # the pipeline attaches frames with the camera path on
    return detected(job, settings.camera.detect(job.frame, camera, seconds))


def detected(job: WindowJob, found: FrameDetections | None) -> WindowJob:
    """``job`` with ``found``, its frame's detections, in place of the frame (None: the frame
    was undecodable, the window goes to the LiDAR-only finder)."""
    if found is None:
        return replace(job, frame=None, view=None)
    return replace(job, frame=None, detections=found.detections, mask_scale=found.scale)


@dataclass(frozen=True)
class DetectionJob:
    """A window's camera frame, only to be detected where the detector is (``detect_frame``):
    for a window split between processes whose own process opens no detector."""

    frame: CameraFrame


@dataclass
class DetectionResult:
    """A DetectionJob's result: the frame's detections (None: undecodable), and the counts
    and seconds of the detection (see ``FrameDetector.detect``)."""

    found: FrameDetections | None
    camera: Counter[str]
    seconds: Counter[str]


def detect_frame(request: DetectionJob, settings: WindowSettings) -> DetectionResult:
    """The DetectionJob's frame detected by ``settings.camera``."""
    assert settings.camera is not None
    camera: Counter[str] = Counter()
    seconds: Counter[str] = Counter()
    return DetectionResult(settings.camera.detect(request.frame, camera, seconds), camera,
                           seconds)


def merge_parts(parts: list[WindowResult]) -> WindowResult:
    """The whole window's result from those of its parts 0..n-1 (``WindowJob.part``), in order:
    the counts, rejections and stem-finding seconds of the first (every part finds the same
    candidates, from the same detections: the parts' jobs carry no frame), every part's
    measurements and its occluders' and measurement seconds."""
    first = parts[0]
    seconds = Counter(first.seconds)
    for part in parts[1:]:
        for key in ("occluders", "measure"):
            seconds[key] += part.seconds[key]
    return WindowResult(first.counters, first.rejections,
                        [r for part in parts for r in part.results], first.bias_cov, seconds,
                        first.camera)


def stem_points(
    job: WindowJob, settings: WindowSettings, counters: Counter[str], rejections: Counter[str],
    seconds: Counter[str],
) -> list[StemPoints]:
    """The measurement's inputs: the LiDAR-only finder's stems and, with a camera view, the
    stems its detections select plus the finder's that no detection covers (see
    edge.perception.camera_merge), those that ``job.part`` measures with the window's points
    in front of them (edge.perception.occluders; the others' None). Counts go into
    ``counters`` and ``rejections``."""
    start = time.perf_counter()
    candidates = find_stems(job.xyz, job.sensor_xyz, job.ground_z, settings.stems, rejections)
    seconds["stems"] += time.perf_counter() - start
    image: list[CameraCandidate] = []
    if job.view is not None:
        start = time.perf_counter()
        a = settings.association
        image = associate(job.xyz, job.sensor_xyz, job.ground_z, job.view, job.detections, a,
                          rejections, mask_scale=job.mask_scale, lidar_stems=candidates,
                          stem_config=settings.stems)
        candidates = lidar_outside_camera(job.view, image, candidates, a,
                                          keep_in_view=settings.keep_lidar_in_view,
                                          counters=counters)
        seconds["association"] += time.perf_counter() - start
        counters["windows_camera"] += 1
    else:
        counters["windows_lidar_only"] += 1
    counters["candidates"] += len(candidates) + len(image)
    counters["candidates_lidar"] += len(candidates)
    counters["candidates_camera"] += len(image)
    # the jitter varies from one window to the next: the random part, not the common bias
    bias_cov = psd(job.pose_cov_en * settings.gnss_bias_fraction
                   - job.pose_jitter_m**2 * np.eye(2))
    range_sigma_m = settings.range_sigma_m if job.range_sigma_m is None else job.range_sigma_m
    every = [*candidates, *image]
    start = time.perf_counter()
    occluders: list[Occluders | None] = [None] * len(every)
    mine = range(len(every))[part_of(len(every), job.part)]  # those this part measures
    if mine:
        m = settings.measure  # the measurement's slice range, its rings taken whole
        front = FrontPoints.of_window(job.xyz, job.sensor_xyz, job.ground_z,
                                      m.slice_low_m - m.ring_margin_m,
                                      m.slice_high_m + m.ring_margin_m)
    for i in mine:  # the candidate's own points are its own occluders already
        c = every[i]
        idx = np.setdiff1d(front.in_front_of((c.east_m, c.north_m), c.radius_m), c.index)
        occluders[i] = Occluders(job.xyz[idx, :2],
                                 beam_elevation(job.xyz[idx], job.sensor_xyz[idx]),
                                 job.sweep[idx])
    seconds["occluders"] += time.perf_counter() - start
    points = []
    for cand, occ in zip(every, occluders, strict=True):
        from_camera = isinstance(cand, CameraCandidate)
        points.append(StemPoints(
            t_ns=job.t_mid_ns,
            xyz=job.xyz[cand.index],
            sensor_xyz=job.sensor_xyz[cand.index],
            ground_z=cand.ground_z,
            pose_cov_en=job.pose_cov_en,
            pose_bias_cov_en=bias_cov,
            heading_sigma_rad=job.heading_sigma_rad,
            range_sigma_m=range_sigma_m,
            angle_sigma_rad=settings.angle_sigma_rad,
            extrinsic_sigma_xyz_m=settings.extrinsic_sigma_xyz_m,
            extrinsic_sigma_rpy_rad=settings.extrinsic_sigma_rpy_rad,
            seg_uncertainty=cand.seg_uncertainty if from_camera else 0.0,
            detection_score=cand.detection_score if from_camera else 1.0,
            box_size_px=cand.box_size_px if from_camera else None,
            source="camera" if from_camera else "lidar",
            sweep=job.sweep[cand.index],
            lean=cand.lean,
            cluttered=not from_camera and cand.cluttered,
            occluders=occ,
        ))
    return points
