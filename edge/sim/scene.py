"""The synthetic forest plot: terrain, stems, undergrowth and fallen logs.

Frames: site ENU metres (east x, north y, up z) on the tangent plane at ``Scene.origin_llh``;
angles in radians unless a name says ``_deg``. ``make_scene(seed)`` is a pure function of its
arguments: the same seed gives the same forest for every lane, so several vehicles (lanes) can
cover one plot.

Lanes are east-west strip roads at ``Scene.lanes_north_m``; no stem, shrub or log stands inside a
lane's corridor, so the vehicle drives freely and the trees stand 1-10 m from its path.

This module is the generator (``make_scene`` and its helpers, one random stream per object kind
from edge.sim.seeding); the objects it returns (Terrain, Stem, Shrub, Log, Scene, crown_volumes
and the constants) are defined in edge.sim.forest and re-exported here, so ``edge.sim.scene``
stays the Scene API.
"""

from __future__ import annotations

import numpy as np

from edge.sim.forest import _GIRTH_SAMPLES as _GIRTH_SAMPLES  # re-exported
from edge.sim.forest import (
    BREAST_HEIGHT_M,
    DEFAULT_BOUNDS,
    DEFAULT_N_TREES,
    DEFAULT_ORIGIN_LLH,
    Log,
    Scene,
    Shrub,
    Stem,
    Terrain,
)
from edge.sim.forest import _float_array as _float_array  # re-exported
from edge.sim.forest import crown_volumes as crown_volumes  # re-exported
from edge.sim.seeding import generator


def _terrain(rng: np.random.Generator, max_slope: float) -> Terrain:
    slope_dir = rng.uniform(0, 2 * np.pi)
    slope = rng.uniform(0.0, max_slope)
    n_waves = 4
    wavelength = rng.uniform(12.0, 40.0, n_waves)
    direction = rng.uniform(0, 2 * np.pi, n_waves)
    k = 2 * np.pi / wavelength
    amp = rng.uniform(0.05, 0.3, n_waves)
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    t0 = Terrain(
        slope_e=float(slope * np.cos(slope_dir)),
        slope_n=float(slope * np.sin(slope_dir)),
        amp_m=tuple(float(a) for a in amp),
        ke=tuple(float(x) for x in k * np.cos(direction)),
        kn=tuple(float(x) for x in k * np.sin(direction)),
        phase=tuple(float(p) for p in phase),
    )
    off = float(t0.height(np.array(0.0), np.array(0.0)))
    return Terrain(t0.slope_e, t0.slope_n, t0.amp_m, t0.ke, t0.kn, t0.phase, offset_m=off)


def _dist_to_lanes(n: np.ndarray, lanes: tuple[float, ...]) -> np.ndarray:
    return np.min(np.abs(np.asarray(n)[..., None] - np.asarray(lanes)), axis=-1)


def _draw_dbh(
    rng: np.random.Generator, n: int, mean_cm: float, sd_cm: float, lo: float, hi: float
) -> np.ndarray:
    """Truncated lognormal with the given mean and sd (cm), by vectorised redraws."""
    s2 = np.log(1.0 + (sd_cm / mean_cm) ** 2)
    mu = np.log(mean_cm) - s2 / 2
    out = rng.lognormal(mu, np.sqrt(s2), n)
    for _ in range(100):
        bad = (out < lo) | (out > hi)
        if not bad.any():
            break
        out[bad] = rng.lognormal(mu, np.sqrt(s2), int(bad.sum()))
    return np.clip(out, lo, hi)


def _place_trees(rng: np.random.Generator, n: int, bounds, lanes, corridor, min_spacing):
    """Rejection sampling with a minimum spacing (a loop per tree, not per point)."""
    e0, e1, n0, n1 = bounds
    pts: list[tuple[float, float]] = []
    for _ in range(200):
        cand = np.column_stack([rng.uniform(e0, e1, 4 * n), rng.uniform(n0, n1, 4 * n)])
        cand = cand[_dist_to_lanes(cand[:, 1], lanes) > corridor]
        for c in cand:
            if len(pts) >= n:
                break
            if pts:
                d = np.hypot(*(np.asarray(pts) - c).T)
                if d.min() < min_spacing:
                    continue
            pts.append((float(c[0]), float(c[1])))
        if len(pts) >= n:
            break
    return np.asarray(pts).reshape(-1, 2)


def _stem(
    rng: np.random.Generator, tree_id: int, xy, dbh_cm: float, terrain: Terrain, max_lean_deg: float
) -> Stem:
    h_model = BREAST_HEIGHT_M + dbh_cm**2 / (1.6 + 0.22 * dbh_cm) ** 2
    height = float(h_model * rng.uniform(0.88, 1.12) + 2.0)
    lean = float(np.deg2rad(min(abs(rng.normal(0.0, max_lean_deg / 2.5)), max_lean_deg)))
    kind = rng.choice(3, p=[0.4, 0.35, 0.25])  # 0 elliptic, 1 lobed, 2 irregular
    ks = [2, 3, 4, 5]
    amp = [rng.uniform(0.02, 0.12), rng.uniform(0.0, 0.02), rng.uniform(0.0, 0.015), 0.0]
    if kind == 1:
        amp[2] = rng.uniform(0.02, 0.05)
        amp[3] = rng.uniform(0.01, 0.03)
    elif kind == 2:
        amp[1] = rng.uniform(0.02, 0.05)
        amp[3] = rng.uniform(0.01, 0.025)
        ks.append(7)
        amp.append(rng.uniform(0.005, 0.015))
    phases = rng.uniform(0, 2 * np.pi, len(ks))
    z = float(terrain.height(np.array(xy[0]), np.array(xy[1])))
    proto = Stem(
        tree_id=tree_id,
        base_enu=np.array([xy[0], xy[1], z]),
        dbh_cm=float(dbh_cm),
        height_m=height,
        crown_base_m=float(height * rng.uniform(0.35, 0.6)),
        lean_rad=lean,
        lean_azimuth_rad=float(rng.uniform(0, 2 * np.pi)),
        r_bh_m=dbh_cm / 200.0,
        harmonic_k=tuple(ks),
        harmonic_amp=tuple(float(a) for a in amp),
        harmonic_phase=tuple(float(p) for p in phases),
        buttress=float(rng.uniform(0.1, 0.45)),
        buttress_scale_m=float(rng.uniform(0.2, 0.4)),
        n_roots=int(rng.integers(4, 7)),
        roots_phase=float(rng.uniform(0, 2 * np.pi)),
        taper_exp=float(rng.uniform(0.7, 1.0)),
        reflectivity=int(rng.integers(25, 60)),
    )
    scale = (np.pi * dbh_cm / 100.0) / proto.girth_m()
    return Stem(**{**proto.__dict__, "r_bh_m": proto.r_bh_m * scale})


def make_scene(
    seed: int,
    *,
    n_trees: int = DEFAULT_N_TREES,
    bounds: tuple[float, float, float, float] = DEFAULT_BOUNDS,
    n_lanes: int = 2,
    origin_llh: tuple[float, float, float] = DEFAULT_ORIGIN_LLH,
    dbh_mean_cm: float = 28.0,
    dbh_sd_cm: float = 12.0,
    dbh_range_cm: tuple[float, float] = (10.0, 70.0),
    min_spacing_m: float = 2.5,
    max_lean_deg: float = 5.0,
    max_slope: float = 0.10,
    n_shrubs: int | None = None,
    tall_undergrowth_fraction: float = 0.3,
    n_logs: int = 4,
    corridor_half_width_m: float = 2.2,
) -> Scene:
    """A forest plot determined by ``seed`` and the keyword arguments only (never the lane).

    ``n_trees`` stems (DBH a truncated lognormal of ``dbh_mean_cm`` / ``dbh_sd_cm`` within
    ``dbh_range_cm``) at least ``min_spacing_m`` apart; ``n_shrubs`` undergrowth ellipsoids
    (default: one per 20 m^2 of plot, at most 150; a share ``tall_undergrowth_fraction``
    reaching above breast height, many near stems); ``n_logs`` fallen logs. Lanes are
    ``n_lanes`` east-west strip roads evenly spaced across ``bounds``.
    """
    if n_trees < 0 or n_lanes < 1:
        raise ValueError("n_trees must be >= 0 and n_lanes >= 1")
    e0, e1, n0, n1 = bounds
    spacing = (n1 - n0) / n_lanes
    lanes = tuple(float(n0 + (k + 0.5) * spacing) for k in range(n_lanes))
    terrain = _terrain(generator(seed, "scene.terrain"), max_slope)

    rng = generator(seed, "scene.trees")
    xy = _place_trees(rng, n_trees, bounds, lanes, corridor_half_width_m, min_spacing_m)
    dbh = _draw_dbh(rng, len(xy), dbh_mean_cm, dbh_sd_cm, *dbh_range_cm)
    stems = tuple(
        _stem(rng, i + 1, xy[i], float(dbh[i]), terrain, max_lean_deg) for i in range(len(xy))
    )

    rng = generator(seed, "scene.shrubs")
    area = (e1 - e0) * (n1 - n0)
    n_sh = int(min(area / 20.0, 150)) if n_shrubs is None else n_shrubs
    shrubs = []
    near_stem = rng.random(n_sh) < 0.4
    for i in range(n_sh):
        if near_stem[i] and stems:
            s = stems[int(rng.integers(len(stems)))]
            ang = rng.uniform(0, 2 * np.pi)
            dist = s.r_bh_m + rng.uniform(0.3, 1.5)
            c = s.base_enu[:2] + dist * np.array([np.cos(ang), np.sin(ang)])
        else:
            c = np.array([rng.uniform(e0, e1), rng.uniform(n0, n1)])
        tall = rng.random() < tall_undergrowth_fraction
        height = rng.uniform(1.4, 2.6) if tall else rng.uniform(0.3, 1.2)
        radius = rng.uniform(0.25, 0.8) if tall else rng.uniform(0.25, 1.0)
        if _dist_to_lanes(np.array(c[1]), lanes) < corridor_half_width_m + radius:
            continue
        z = float(terrain.height(np.array(c[0]), np.array(c[1])))
        shrubs.append(
            Shrub(
                center_enu=np.array([c[0], c[1], z + height / 2 - 0.05]),
                radius_m=float(radius),
                height_m=float(height),
                density=float(rng.uniform(1.0, 4.0)),
                reflectivity=int(rng.integers(8, 35)),
            )
        )

    rng = generator(seed, "scene.logs")
    logs = []
    for _ in range(20 * max(n_logs, 1)):
        if len(logs) >= n_logs:
            break
        c = np.array([rng.uniform(e0, e1), rng.uniform(n0, n1)])
        length = rng.uniform(2.5, 7.0)
        ang = rng.uniform(0, 2 * np.pi)
        radius = rng.uniform(0.08, 0.22)
        d = 0.5 * length * np.array([np.cos(ang), np.sin(ang)])
        ends = np.stack([c - d, c + d])
        samples = np.linspace(ends[0], ends[1], 16)
        if _dist_to_lanes(samples[:, 1], lanes).min() < corridor_half_width_m + radius:
            continue
        sxy = np.array([s.base_enu[:2] for s in stems]).reshape(-1, 2)
        if len(sxy):
            dd = np.hypot(
                samples[:, None, 0] - sxy[None, :, 0], samples[:, None, 1] - sxy[None, :, 1]
            )
            if dd.min() < 0.9:
                continue
        z = terrain.height(ends[:, 0], ends[:, 1]) + radius
        logs.append(
            Log(
                p0_enu=np.array([ends[0, 0], ends[0, 1], z[0]]),
                p1_enu=np.array([ends[1, 0], ends[1, 1], z[1]]),
                radius_m=float(radius),
                reflectivity=int(rng.integers(20, 45)),
            )
        )

    return Scene(
        seed=seed,
        origin_llh=tuple(float(x) for x in origin_llh),
        terrain=terrain,
        stems=stems,
        shrubs=tuple(shrubs),
        logs=tuple(logs),
        bounds=tuple(float(b) for b in bounds),
        lanes_north_m=lanes,
        corridor_half_width_m=corridor_half_width_m,
    )


SCENE_API_READY = True
