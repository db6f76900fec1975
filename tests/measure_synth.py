"""A ray-casting generator of single-scan stem candidates for the edge.measure tests.

A VLP-16-like sensor (16 rings 2 deg apart, 0.2 deg azimuth step) passes a vertical stem whose
section is r(phi) = R (1 + sum_k a_k cos(k (phi - phi_k))); rays are cast against the outline
(points on the visible side only), the ground and an optional sapling in front (undergrowth:
occlusion plus clutter points). The beam has a footprint (VLP-16 datasheet: 12.7 mm at the exit,
3.0 mrad divergence; half-width w = (exit + div x range) / 2) and a return fires while the
footprint clips the stem: a beam whose centre passes within w of the silhouette (on either side)
sees a stem fraction f = (margin + w) / (2 w), and its echo merges with the background's into the
energy-weighted mean range when the two lie within the merge window (mixed pixel), else the
stronger echo wins (a clean stem range out to the full w outside the silhouette). The same
physics as the project's simulator and a real sensor. Other defects: range noise, beam-angle
noise, RTK-float pose bias plus noise, heading and extrinsic errors. The true DBH is the tape's:
the convex hull's perimeter / pi; the true position is the stem axis. Frames: site ENU m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from edge.measure.types import StemPoints

VLP16_ELEV_RAD = np.radians(np.arange(-15, 16, 2, dtype=float))
AZ_STEP_RAD = np.radians(0.2)


@dataclass(frozen=True)
class SynthStem:
    """Truth of one generated candidate."""

    dbh_cm: float
    centre_en: np.ndarray
    kind: str  # "circle" | "ellipse" | "lobed"
    clutter: bool
    range_m: float


@dataclass(frozen=True)
class Defects:
    """Switches and sizes of the generator's defects (1-sigma values)."""

    range_sigma_m: float = 0.03
    angle_sigma_rad: float = 0.0015
    divergence_rad: float = 0.003  # full angle
    exit_width_m: float = 0.0127  # beam width at the exit window
    mixed_pixels: bool = True
    mix_window_m: float = 10.0  # echoes closer than this merge into one
    # the stand behind a stem edge: the next stem along a horizontal ray lies at an exponential
    # free path of mean 1 / (density x mean DBH) (a Poisson stand); the ground for down rings
    stand_density_per_ha: float = 500.0
    stand_mean_dbh_m: float = 0.30
    clutter_prob: float = 0.3
    pose_bias_sigma_m: float = 0.10
    pose_noise_sigma_m: float = 0.02
    heading_sigma_rad: float = 0.003
    extrinsic_xyz_m: tuple[float, float, float] = (0.01, 0.01, 0.01)
    extrinsic_rpy_rad: tuple[float, float, float] = (0.0017, 0.0017, 0.0035)
    ground_known_prob: float = 0.5


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ray_polygon(origin: np.ndarray, dirs: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) along each unit ray (R, 2) to a closed polygon (M, 2); inf: miss."""
    a = poly
    e = np.roll(poly, -1, axis=0) - poly
    denom = _cross(dirs[:, None, :], e[None, :, :])
    ao = a[None, :, :] - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(ao, e[None, :, :]) / denom
        s = _cross(ao, dirs[:, None, :]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
    return np.where(ok, t, np.inf).min(axis=1)


def ray_circle(origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray, r: float) -> np.ndarray:
    """Distance along unit rays to a circle's near side; inf where missed."""
    oc = centre - origin
    b = dirs @ oc
    disc = b**2 - (oc @ oc - r * r)
    t = b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 0), t, np.inf)


def _margin(origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray, poly_local: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Per unit ray (R, 2): the outline radius minus the ray's closest distance to the centre
    (m; > 0 inside the silhouette) and the range of that closest approach (m)."""
    oc = centre - origin
    t_c = dirs @ oc
    q = origin + t_c[:, None] * dirs - centre
    d_min = np.hypot(q[:, 0], q[:, 1])
    phi_poly = np.arctan2(poly_local[:, 1], poly_local[:, 0])
    r_poly = np.hypot(poly_local[:, 0], poly_local[:, 1])
    o = np.argsort(phi_poly)
    r_at = np.interp(np.arctan2(q[:, 1], q[:, 0]), phi_poly[o], r_poly[o], period=2 * np.pi)
    return r_at - d_min, t_c


def _outline(rng: np.random.Generator, kind: str, radius: float, n: int = 360) -> np.ndarray:
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    amp = np.zeros(4)
    if kind == "ellipse":
        amp[0] = rng.uniform(0.02, 0.10)
    elif kind == "lobed":
        amp[0] = rng.normal(0, 0.04)
        amp[1:] = rng.uniform(0.005, 0.03, 3) * rng.choice([-1, 1], 3)
    ph = rng.uniform(0, 2 * np.pi, 4)
    r = radius * (1 + sum(amp[j] * np.cos((j + 2) * (phi - ph[j])) for j in range(4)))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def synth_stem(
    rng: np.random.Generator,
    kind: str,
    defects: Defects = Defects(),
    geometry_rng: np.random.Generator | None = None,
    range_m: float | None = None,
    lateral_m: float = 0.0,
) -> tuple[StemPoints, SynthStem]:
    """One candidate of a stem of the given kind seen from one side at 1-10 m (or range_m), the
    sensor moved lateral_m across the view (another sweep of a window from a moving vehicle).
    geometry_rng (default rng) draws the stem and the view; rng the noise and defects."""
    dfx = defects
    geo = rng if geometry_rng is None else geometry_rng
    radius = geo.uniform(0.075, 0.30)
    centre = geo.uniform(-50, 50, 2)
    ground = geo.uniform(-2, 2)
    slope = geo.normal(0, 0.05, 2)
    poly_local = _outline(geo, kind, radius)
    hull = ConvexHull(poly_local)
    dbh_true = 100 * hull.area / np.pi  # in 2-D, ConvexHull.area is the perimeter
    poly = poly_local + centre
    d = geo.uniform(1.0 + radius, 10.0) if range_m is None else range_m
    psi = geo.uniform(0, 2 * np.pi)
    view = np.array([np.cos(psi), np.sin(psi)])
    sensor = centre - d * view + lateral_m * np.array([-view[1], view[0]])
    h_s = geo.uniform(0.9, 2.0)
    sensor_z = ground + h_s
    half = np.arcsin(min(1.0, 1.6 / d))
    phase = rng.uniform(0, AZ_STEP_RAD)
    az_grid = np.arange(psi - half + phase, psi + half, AZ_STEP_RAD)  # reported azimuths (CCW)
    az_true = az_grid + rng.normal(0, dfx.angle_sigma_rad, az_grid.size)
    dirs = np.column_stack([np.cos(az_true), np.sin(az_true)])
    t_stem = ray_polygon(sensor, dirs, poly)
    margin, t_close = _margin(sensor, dirs, centre, poly_local)
    w_fp = 0.5 * (dfx.exit_width_m + dfx.divergence_rad * t_close)
    straddle = (np.abs(margin) < w_fp) & (t_close > 0)
    frac = np.clip((margin + w_fp) / (2 * w_fp), 0.0, 1.0)
    t_edge_stem = np.where(np.isfinite(t_stem), t_stem, t_close)  # the stem part's range
    # what lies behind a stem edge at breast height: the next stem of the stand (one per edge
    # side: neighbouring beams see the same one), at an exponential free path; part of the scene
    # and the view, so drawn by geo
    free_path = 1.0 / (dfx.stand_density_per_ha * 1e-4 * dfx.stand_mean_dbh_m)
    back_lr = geo.exponential(free_path, 2)
    t_back_far = t_edge_stem + np.where(az_grid < psi, back_lr[0], back_lr[1])
    clutter = geo.random() < dfx.clutter_prob and d - radius > 0.6
    if clutter:  # a sapling between sensor and stem
        s_d = geo.uniform(0.3, min(1.5, d - radius - 0.2))
        lateral = geo.uniform(-1.5, 1.5) * radius
        s_c = centre - (radius + s_d) * view + lateral * np.array([-view[1], view[0]])
        t_sap = ray_circle(sensor, dirs, s_c, geo.uniform(0.01, 0.03))
    else:
        s_c, t_sap = None, np.full(az_grid.size, np.inf)
    pts, kinds = [], []
    for elev in VLP16_ELEV_RAD:
        tan_e = np.tan(elev)
        t_ground = np.where(elev < 0, h_s / max(-tan_e, 1e-9), np.inf)
        # the sapling is 0..2.5 m tall, the stem is tall
        t_sap_e = np.where(sensor_z + t_sap * tan_e < ground + 2.5, t_sap, np.inf)
        t_g = np.full(az_grid.size, t_ground)
        # an edge return: the footprint clips the stem (nothing in front of the stem part)
        edge = straddle & (t_edge_stem < np.minimum(t_sap_e, t_g))
        t_clip = np.where(edge & ~np.isfinite(t_stem), t_edge_stem, np.inf)
        t_hit = np.minimum.reduce([t_stem, t_clip, t_sap_e, t_g])
        kind_hit = np.select(
            [t_hit == t_sap_e, t_hit == t_stem, t_hit == t_clip, t_hit == t_g],
            [3, 1, 1, 2], 0,
        )
        if dfx.mixed_pixels:
            # the surface behind the edge: the ground (down rings) or the background
            t_b = np.where(t_g > t_edge_stem, np.minimum(t_g, t_back_far), t_back_far)
            es = frac / np.maximum(t_edge_stem, 1.0) ** 2
            eb = np.where(np.isfinite(t_b), (1 - frac) / np.maximum(t_b, 1.0) ** 2, 0.0)
            t_b_safe = np.where(np.isfinite(t_b), t_b, t_edge_stem)
            close = np.isfinite(t_b) & (t_b - t_edge_stem < dfx.mix_window_m)
            merged = (es * t_edge_stem + eb * t_b_safe) / np.maximum(es + eb, 1e-12)
            t_new = np.where(close, merged, np.where(es >= eb, t_edge_stem, t_b))
            t_hit = np.where(edge, t_new, t_hit)
            kind_hit = np.where(edge & close, 4, kind_hit)
        else:
            t_hit = np.where(edge, t_edge_stem, t_hit)
        t_hit = np.where(np.isfinite(t_hit), t_hit, np.nan)
        keep = np.isfinite(t_hit) & (kind_hit > 0)
        rho = t_hit[keep] / np.cos(elev) + rng.normal(0, dfx.range_sigma_m, keep.sum())
        th = rho * np.cos(elev)
        xy = sensor + th[:, None] * np.column_stack([np.cos(az_grid[keep]), np.sin(az_grid[keep])])
        z = sensor_z + rho * np.sin(elev)
        z = np.where(kind_hit[keep] == 2, z + slope @ (xy - centre).T, z)
        pts.append(np.column_stack([xy, z]))
        kinds.append(kind_hit[keep])
    xyz = np.concatenate(pts)
    # the perception's cluster: within 1.5 m of the stem, 0..2.5 m above ground
    near = (np.linalg.norm(xyz[:, :2] - centre, axis=1) < 1.5) & (xyz[:, 2] < ground + 2.5)
    xyz = xyz[near]
    # pose and extrinsic errors: the recorded frame is off the true one
    bias = rng.normal(0, dfx.pose_bias_sigma_m, 2)
    noise = rng.normal(0, dfx.pose_noise_sigma_m, 2)
    ex_xyz = rng.normal(0, dfx.extrinsic_xyz_m)
    ex_rpy = rng.normal(0, dfx.extrinsic_rpy_rad)
    dyaw = ex_rpy[2] + rng.normal(0, dfx.heading_sigma_rad)
    rel = xyz - np.array([*sensor, sensor_z])
    tilt_x, tilt_y = ex_rpy[0], ex_rpy[1]
    rel_t = rel.copy()
    rel_t[:, 2] += rel[:, 0] * tilt_y - rel[:, 1] * tilt_x
    rel_t[:, 0] -= rel[:, 2] * tilt_y
    rel_t[:, 1] += rel[:, 2] * tilt_x
    rel_t[:, :2] = rel_t[:, :2] @ _rot(dyaw).T
    sensor_rep = np.array([*(sensor + bias + noise + ex_xyz[:2]), sensor_z + ex_xyz[2]])
    xyz_rep = sensor_rep + rel_t
    ground_z = ground + rng.normal(0, 0.02) if rng.random() < dfx.ground_known_prob else None
    points = StemPoints(
        t_ns=1_700_000_000_000_000_000,
        xyz=xyz_rep,
        sensor_xyz=np.repeat(sensor_rep[None, :], len(xyz_rep), axis=0),
        ground_z=ground_z,
        pose_cov_en=(dfx.pose_bias_sigma_m**2 + dfx.pose_noise_sigma_m**2) * np.eye(2),
        pose_bias_cov_en=dfx.pose_bias_sigma_m**2 * np.eye(2),
        heading_sigma_rad=dfx.heading_sigma_rad,
        range_sigma_m=dfx.range_sigma_m,
        angle_sigma_rad=dfx.angle_sigma_rad,
        extrinsic_sigma_xyz_m=dfx.extrinsic_xyz_m,
        extrinsic_sigma_rpy_rad=dfx.extrinsic_rpy_rad,
        seg_uncertainty=0.0,
        detection_score=1.0,
        box_size_px=None,
        source="lidar",
    )
    return points, SynthStem(dbh_true, centre, kind, clutter, d)


KINDS = ("circle", "ellipse", "lobed")


@dataclass(frozen=True)
class SynthResult:
    """One generated candidate, its truth and what measure_stem made of it."""

    truth: SynthStem
    observation: object  # StemObservation | Rejection


def run_synthetic_set(n: int, seed: int, defects: Defects = Defects()) -> list[SynthResult]:
    """n candidates, the kinds in turn, measured one by one with the default MeasureConfig."""
    from edge.measure.stem import measure_stem

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        points, truth = synth_stem(rng, KINDS[i % len(KINDS)], defects)
        out.append(SynthResult(truth, measure_stem(points)))
    return out


def summarise(results: list[SynthResult]) -> dict[str, dict[str, float]]:
    """Coverage (95 % DBH interval; position inside the 95 % ellipse, chi2(2) = 5.991) and DBH
    errors (cm) of the reconciled estimate and of the uncorrected circle fit (the pipeline's robust
    fit before the short-arc debias), per group; mean per-stage budget (cm / m)."""
    from edge.measure.types import StemObservation

    obs = [r for r in results if isinstance(r.observation, StemObservation)]
    groups = {
        "all": obs,
        **{k: [r for r in obs if r.truth.kind == k] for k in KINDS},
        "clutter": [r for r in obs if r.truth.clutter],
        "no_clutter": [r for r in obs if not r.truth.clutter],
        "range<4m": [r for r in obs if r.truth.range_m < 4],
        "range>=7m": [r for r in obs if r.truth.range_m >= 7],
    }
    table = {}
    for name, rs in groups.items():
        if not rs:
            continue
        est = np.array([r.observation.dbh_cm for r in rs])
        circ = np.array([r.observation.features["circle_fit_dbh_cm"] for r in rs])
        true = np.array([r.truth.dbh_cm for r in rs])
        sig = np.array([r.observation.sigma_dbh_cm for r in rs])
        m2 = []
        for r in rs:
            e = np.array([r.observation.east_m, r.observation.north_m]) - r.truth.centre_en
            m2.append(e @ np.linalg.solve(r.observation.cov_en, e))
        err, cerr = est - true, circ - true
        table[name] = {
            "n": float(len(rs)),
            "dbh_coverage": float(np.mean(np.abs(err) <= 1.96 * sig)),
            "position_coverage": float(np.mean(np.array(m2) <= 5.991)),
            "mae_cm": float(np.mean(np.abs(err))),
            "bias_cm": float(np.mean(err)),
            "rmse_cm": float(np.sqrt(np.mean(err**2))),
            "circle_mae_cm": float(np.mean(np.abs(cerr))),
            "circle_bias_cm": float(np.mean(cerr)),
            "circle_rmse_cm": float(np.sqrt(np.mean(cerr**2))),
            "median_sigma_cm": float(np.median(sig)),
        }
    stages = obs[0].observation.budget.keys() if obs else []
    table["budget_dbh_cm"] = {
        s: float(np.mean([r.observation.budget[s] for r in obs])) for s in stages
    }
    table["budget_position_m"] = {
        s: float(np.mean([r.observation.position_budget[s] for r in obs])) for s in stages
    }
    rejected: dict[str, float] = {}
    for r in results:
        if not isinstance(r.observation, StemObservation):
            rejected[r.observation.reason] = rejected.get(r.observation.reason, 0) + 1
    table["rejections"] = rejected
    return table


def print_summary(table: dict[str, dict[str, float]]) -> None:
    """The figures as a plain table (the calibration test and tests/measure_report.py)."""
    for name, row in table.items():
        if "n" in row:
            print(
                f"{name:11s} n={int(row['n']):4d} cov_dbh={row['dbh_coverage']:.3f} "
                f"cov_pos={row['position_coverage']:.3f} | reconciled MAE={row['mae_cm']:.2f} "
                f"bias={row['bias_cm']:+.2f} RMSE={row['rmse_cm']:.2f} | circle fit "
                f"MAE={row['circle_mae_cm']:.2f} bias={row['circle_bias_cm']:+.2f} "
                f"RMSE={row['circle_rmse_cm']:.2f} | median sigma={row['median_sigma_cm']:.2f}"
            )
        else:
            print(f"{name}: " + ", ".join(f"{k}={v:.3g}" for k, v in row.items()))
