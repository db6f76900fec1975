"""Synthetic stem observations with a known truth, for the benchmark and the tests.

Each true tree gets one systematic error b ~ N(0, S) drawn once (common to all its scans) and each
scan an independent error e_i ~ N(0, R_i) with R_i varying by scan, exactly the model that
edge.fusion.track assumes. :func:`drive_by` adds what RTK float does: a GNSS bias that drifts
(Gauss-Markov) and is common to every tree seen at the same time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from edge.measure.types import StemObservation

T0_NS = 1_780_000_000_000_000_000  # 2026-05-28T... UTC, an arbitrary int64 epoch


@dataclass(frozen=True)
class TrueTree:
    """A true stem: site ENU position (m) and tape DBH (cm)."""

    tree_id: int
    east_m: float
    north_m: float
    dbh_cm: float


def observation(
    t_ns: int,
    east_m: float,
    north_m: float,
    dbh_cm: float,
    *,
    sigma_pos_random_m: float = 0.02,
    sigma_pos_systematic_m: float = 0.015,
    sigma_dbh_random_cm: float = 1.0,
    sigma_dbh_systematic_cm: float = 0.5,
    based_on: str = "circle+extreme",
    source: str = "lidar",
    view_azimuth_rad: float = 0.0,
    sigma_dbh_outline_cm: tuple[float, ...] = (),
) -> StemObservation:
    """One StemObservation with isotropic position covariances of the given sigmas (the outline
    share of the systematic DBH sigma as StemObservation has it)."""
    return StemObservation(
        t_ns=int(t_ns),
        east_m=float(east_m),
        north_m=float(north_m),
        cov_en_random=np.eye(2) * sigma_pos_random_m**2,
        cov_en_systematic=np.eye(2) * sigma_pos_systematic_m**2,
        dbh_cm=float(dbh_cm),
        sigma_dbh_random_cm=float(sigma_dbh_random_cm),
        sigma_dbh_systematic_cm=float(sigma_dbh_systematic_cm),
        ground_z=0.0,
        n_points=40,
        arc_deg=120.0,
        range_m=4.0,
        based_on=based_on,
        source=source,
        view_azimuth_rad=float(view_azimuth_rad),
        sigma_dbh_outline_cm=tuple(float(v) for v in sigma_dbh_outline_cm),
    )


def forest(n_trees: int, rng: np.random.Generator, *, spacing_m: float = 3.0) -> list[TrueTree]:
    """n_trees on a jittered square grid of ``spacing_m`` metres, DBH 10..60 cm."""
    side = int(np.ceil(np.sqrt(n_trees)))
    ij = np.stack(np.unravel_index(np.arange(n_trees), (side, side)), axis=1).astype(float)
    xy = ij * spacing_m + rng.uniform(-0.3, 0.3, size=(n_trees, 2)) * spacing_m / 3.0
    dbh = rng.uniform(10.0, 60.0, size=n_trees)
    return [TrueTree(i + 1, xy[i, 0], xy[i, 1], dbh[i]) for i in range(n_trees)]


def scans(
    trees: list[TrueTree],
    n_scans: int,
    rng: np.random.Generator,
    *,
    sigma_pos_random_m: float = 0.02,
    sigma_pos_systematic_m: float = 0.015,
    sigma_dbh_random_cm: float = 1.0,
    sigma_dbh_systematic_cm: float = 0.5,
    scan_period_ns: int = 100_000_000,
) -> list[list[StemObservation]]:
    """n_scans batches, each with one observation of every tree (the random sigmas vary between
    0.5x and 1.5x the given ones from scan to scan; the systematic error is drawn once per tree)."""
    n = len(trees)
    truth = np.array([[t.east_m, t.north_m, t.dbh_cm] for t in trees])
    bias_pos = rng.normal(0.0, sigma_pos_systematic_m, size=(n, 2))
    bias_dbh = rng.normal(0.0, sigma_dbh_systematic_cm, size=n)
    batches: list[list[StemObservation]] = []
    for k in range(n_scans):
        scale = rng.uniform(0.5, 1.5, size=n)
        noise_pos = rng.normal(0.0, 1.0, size=(n, 2)) * (sigma_pos_random_m * scale)[:, None]
        noise_dbh = rng.normal(0.0, 1.0, size=n) * sigma_dbh_random_cm * scale
        pos = truth[:, :2] + bias_pos + noise_pos
        dbh = truth[:, 2] + bias_dbh + noise_dbh
        t_ns = T0_NS + k * scan_period_ns
        batches.append(
            [
                observation(
                    t_ns,
                    pos[i, 0],
                    pos[i, 1],
                    dbh[i],
                    sigma_pos_random_m=sigma_pos_random_m * scale[i],
                    sigma_pos_systematic_m=sigma_pos_systematic_m,
                    sigma_dbh_random_cm=sigma_dbh_random_cm * scale[i],
                    sigma_dbh_systematic_cm=sigma_dbh_systematic_cm,
                )
                for i in range(n)
            ]
        )
    return batches


@dataclass(frozen=True)
class DriveBy:
    """A synthetic drive past a forest: the batches, the GNSS-bias covariance passed with each
    (m^2) and the realised GNSS bias at each batch (m, for the tests' own checks)."""

    batches: list[list[StemObservation]]
    gnss_bias_cov_en: list[np.ndarray]
    gnss_bias_en: np.ndarray


def drive_by(
    trees: list[TrueTree],
    rng: np.random.Generator,
    *,
    speed_mps: float = 1.0,
    visible_m: float = 8.0,
    scan_hz: float = 5.0,
    gnss_sigma_m: float = 0.15,
    gnss_tau_s: float = 10.0,
    sigma_pos_random_m: float = 0.015,
    sigma_pos_other_m: float = 0.01,
    sigma_dbh_random_cm: float = 1.5,
    sigma_dbh_systematic_cm: float = 0.5,
    reported_gnss_sigma_m: float | None = None,
) -> DriveBy:
    """A vehicle moving east at ``speed_mps`` sees every tree within ``visible_m`` (east
    distance) once per scan. All trees seen at one time share the GNSS bias b(t), a first-order
    Gauss-Markov process of 1-sigma ``gnss_sigma_m`` per axis and correlation time
    ``gnss_tau_s`` (RTK float drifts so); each tree also has a constant systematic error (other
    than GNSS) and each scan an independent one. The observations report the GNSS bias as
    systematic (the receiver's sigma: what the pipeline does with gnss_bias_fraction 1), of
    1-sigma ``reported_gnss_sigma_m`` (None: the true ``gnss_sigma_m``; less: a receiver that
    claims more than it delivers)."""
    truth = np.array([[t.east_m, t.north_m, t.dbh_cm] for t in trees])
    n = len(trees)
    x0 = truth[:, 0].min() - visible_m
    x1 = truth[:, 0].max() + visible_m
    dt_s = 1.0 / scan_hz
    times_s = np.arange(0.0, (x1 - x0) / speed_mps, dt_s)
    phi = np.exp(-dt_s / gnss_tau_s)
    # stationary AR(1): b[k] = phi b[k-1] + sqrt(1 - phi^2) sigma w[k], b[-1] ~ N(0, sigma^2)
    steps = rng.normal(0.0, gnss_sigma_m * np.sqrt(1.0 - phi**2), (times_s.size, 2))
    b0 = rng.normal(0.0, gnss_sigma_m, 2)
    bias = lfilter([1.0], [1.0, -phi], steps, axis=0, zi=(phi * b0)[None, :])[0]
    other_pos = rng.normal(0.0, sigma_pos_other_m, (n, 2))
    other_dbh = rng.normal(0.0, sigma_dbh_systematic_cm, n)
    reported = gnss_sigma_m if reported_gnss_sigma_m is None else reported_gnss_sigma_m
    c_cov = np.eye(2) * reported**2
    sys_pos = np.hypot(reported, sigma_pos_other_m)
    batches: list[list[StemObservation]] = []
    covs: list[np.ndarray] = []
    for k, t_s in enumerate(times_s):
        seen = np.flatnonzero(np.abs(truth[:, 0] - (x0 + speed_mps * t_s)) <= visible_m)
        if seen.size == 0:
            continue
        scale = rng.uniform(0.5, 1.5, seen.size)
        pos = (
            truth[seen, :2]
            + bias[k]
            + other_pos[seen]
            + rng.normal(0.0, 1.0, (seen.size, 2)) * (sigma_pos_random_m * scale)[:, None]
        )
        dbh = truth[seen, 2] + other_dbh[seen] + rng.normal(0.0, sigma_dbh_random_cm * scale)
        t_ns = T0_NS + round(t_s * 1e9)
        batches.append(
            [
                observation(
                    t_ns,
                    pos[i, 0],
                    pos[i, 1],
                    dbh[i],
                    sigma_pos_random_m=sigma_pos_random_m * scale[i],
                    sigma_pos_systematic_m=sys_pos,
                    sigma_dbh_random_cm=sigma_dbh_random_cm * scale[i],
                    sigma_dbh_systematic_cm=sigma_dbh_systematic_cm,
                )
                for i in range(seen.size)
            ]
        )
        covs.append(c_cov)
    return DriveBy(batches, covs, bias)
