"""The synthetic forest plot: terrain, stems, undergrowth and fallen logs.

Frames: site ENU metres (east x, north y, up z) on the tangent plane at ``Scene.origin_llh``;
angles in radians unless a name says ``_deg``. ``make_scene(seed)`` is a pure function of its
arguments: the same seed gives the same forest for every lane, so several vehicles (lanes) can
cover one plot.

Lanes are east-west strip roads at ``Scene.lanes_north_m``; no stem, shrub or log stands inside a
lane's corridor, so the vehicle drives freely and the trees stand 1-10 m from its path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull

from edge.sim.seeding import generator

BREAST_HEIGHT_M = 1.3
DEFAULT_ORIGIN_LLH = (61.847400, 24.294800, 180.0)  # boreal forest site, deg, deg, m ellipsoidal
DEFAULT_BOUNDS = (-30.0, 30.0, -20.0, 20.0)
DEFAULT_N_TREES = 40
_GIRTH_SAMPLES = 1024


def _float_array(x) -> np.ndarray:
    """``x`` as a float array, keeping float32 (the fast path of the ray caster), else float64."""
    a = np.asarray(x)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


@dataclass(frozen=True, eq=False)
class Terrain:
    """Ground height: a plane slope plus a smooth undulation (a sum of a few sinusoids).

    ``height = slope_e * e + slope_n * n + sum_k amp_k sin(ke_k e + kn_k n + phase_k) - offset``,
    with ``offset`` chosen so the height at the site origin is 0 m.
    """

    slope_e: float = 0.0
    slope_n: float = 0.0
    amp_m: tuple[float, ...] = ()
    ke: tuple[float, ...] = ()  # rad/m
    kn: tuple[float, ...] = ()  # rad/m
    phase: tuple[float, ...] = ()
    offset_m: float = 0.0

    def height(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Ground height (m, up) at site (e, n) metres; broadcasting (float32 in, float32 out)."""
        e = _float_array(e)
        n = _float_array(n)
        z = self.slope_e * e + self.slope_n * n - self.offset_m
        for a, ke, kn, ph in zip(self.amp_m, self.ke, self.kn, self.phase, strict=True):
            z = z + a * np.sin(ke * e + kn * n + ph)
        return z

    def gradient(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/de, dh/dn), dimensionless, at (e, n); broadcasting."""
        e = _float_array(e)
        n = _float_array(n)
        dt = np.result_type(e, n)
        ge = np.full(np.broadcast(e, n).shape, self.slope_e, dtype=dt)
        gn = np.full(ge.shape, self.slope_n, dtype=dt)
        for a, ke, kn, ph in zip(self.amp_m, self.ke, self.kn, self.phase, strict=True):
            c = a * np.cos(ke * e + kn * n + ph)
            ge = ge + ke * c
            gn = gn + kn * c
        return ge, gn

    def height_and_gradient(
        self, e: np.ndarray, n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(height m, dh/de, dh/dn) at (e, n) in one pass; broadcasting."""
        e = _float_array(e)
        n = _float_array(n)
        z = self.slope_e * e + self.slope_n * n - self.offset_m
        ge = np.full(z.shape, self.slope_e, dtype=z.dtype)
        gn = np.full(z.shape, self.slope_n, dtype=z.dtype)
        for a, ke, kn, ph in zip(self.amp_m, self.ke, self.kn, self.phase, strict=True):
            arg = ke * e + kn * n + ph
            z = z + a * np.sin(arg)
            c = a * np.cos(arg)
            ge = ge + ke * c
            gn = gn + kn * c
        return z, ge, gn

    def normal(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(..., 3) upward unit normals of the ground at (e, n)."""
        ge, gn = self.gradient(e, n)
        v = np.stack([-ge, -gn, np.ones_like(ge)], axis=-1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def max_slope(self) -> float:
        """An upper bound of |grad h| anywhere (dimensionless)."""
        s = np.hypot(self.slope_e, self.slope_n)
        for a, ke, kn in zip(self.amp_m, self.ke, self.kn, strict=True):
            s += abs(a) * np.hypot(ke, kn)
        return float(s)


@dataclass(frozen=True, eq=False)
class Stem:
    """One tree stem: a leaning, tapering, non-circular column from the ground to its top.

    Cross-sections are horizontal: at height ``h`` (m, vertical, above ``base_enu``) the outline
    is ``radius(theta, h)`` about the axis point ``axis_at(h)``, theta counter-clockwise from
    +east. The outline is ``r_bh * taper(h) * (1 + sum_k a_k cos(k (theta - phi_k)))`` times the
    buttress swell ``1 + b exp(-h / h_b) (1 + 0.5 cos(n_roots (theta - phi_roots)))``; ``r_bh``
    is scaled so the girth of the convex hull of the outline at 1.3 m (what a tape measures)
    divided by pi is exactly ``dbh_cm``. (A tape laid perpendicular to a 5 degree lean reads
    cos(5 deg) = 0.996 of that: at most 0.3 cm on a 70 cm stem.)
    """

    tree_id: int
    base_enu: np.ndarray  # (3,) axis point at ground level, site ENU m
    dbh_cm: float
    height_m: float
    crown_base_m: float
    lean_rad: float
    lean_azimuth_rad: float
    r_bh_m: float = 0.1  # outline scale (m): the mean radius at breast height before buttress
    harmonic_k: tuple[int, ...] = ()
    harmonic_amp: tuple[float, ...] = ()
    harmonic_phase: tuple[float, ...] = ()
    buttress: float = 0.0  # relative swell at the ground
    buttress_scale_m: float = 0.4
    n_roots: int = 5
    roots_phase: float = 0.0
    taper_exp: float = 0.8
    reflectivity: int = 40  # VLP-16 calibrated reflectivity of the bark, 0..100

    @property
    def lean_vector(self) -> np.ndarray:
        """(2,) horizontal axis offset (m) per metre of height."""
        t = np.tan(self.lean_rad)
        return np.array([t * np.cos(self.lean_azimuth_rad), t * np.sin(self.lean_azimuth_rad)])

    @property
    def position_enu(self) -> np.ndarray:
        """(3,) the tree's position: the stem centre (axis point) at breast height."""
        return self.axis_at(np.array([BREAST_HEIGHT_M]))[0]

    def axis_at(self, h: np.ndarray) -> np.ndarray:
        """(N, 3) axis points (site ENU m) at heights h (m) above the base."""
        h = np.atleast_1d(np.asarray(h, dtype=np.float64))
        lv = self.lean_vector
        out = np.empty((h.size, 3))
        out[:, 0] = self.base_enu[0] + h.ravel() * lv[0]
        out[:, 1] = self.base_enu[1] + h.ravel() * lv[1]
        out[:, 2] = self.base_enu[2] + h.ravel()
        return out

    def taper(self, h: np.ndarray) -> np.ndarray:
        """Relative radius (1 at breast height, 0 at the top) at heights h (m)."""
        h = np.asarray(h, dtype=np.float64)
        rel = np.clip((self.height_m - h) / (self.height_m - BREAST_HEIGHT_M), 0.0, None)
        return rel**self.taper_exp

    def radius(self, theta: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Outline radius (m) at polar angle theta (rad, ENU, about ``axis_at(h)``) and height h
        (m above the base), with taper, harmonics and buttress swell; broadcasting. 0 above the
        top."""
        theta = np.asarray(theta, dtype=np.float64)
        h = np.asarray(h, dtype=np.float64)
        shape = 1.0
        for k, a, ph in zip(self.harmonic_k, self.harmonic_amp, self.harmonic_phase, strict=True):
            shape = shape + a * np.cos(k * (theta - ph))
        swell = self.buttress * np.exp(-np.clip(h, 0.0, None) / self.buttress_scale_m)
        roots = 1.0 + swell * (1.0 + 0.5 * np.cos(self.n_roots * (theta - self.roots_phase)))
        return self.r_bh_m * self.taper(h) * shape * roots

    def max_radius(self, h: np.ndarray) -> np.ndarray:
        """An upper bound (m) of ``radius(theta, h)`` over theta."""
        h = np.asarray(h, dtype=np.float64)
        shape = 1.0 + float(np.sum(np.abs(self.harmonic_amp)))
        swell = self.buttress * np.exp(-np.clip(h, 0.0, None) / self.buttress_scale_m)
        return self.r_bh_m * self.taper(h) * shape * (1.0 + 1.5 * swell)

    def girth_m(self, h: float = BREAST_HEIGHT_M) -> float:
        """Tape girth (m): perimeter of the convex hull of the outline at height h."""
        th = np.linspace(0.0, 2.0 * np.pi, _GIRTH_SAMPLES, endpoint=False)
        r = self.radius(th, np.full_like(th, h))
        pts = np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        return float(ConvexHull(pts).area)  # in 2-D, "area" is the perimeter


@dataclass(frozen=True, eq=False)
class Shrub:
    """Undergrowth: an ellipsoid of foliage with horizontal semi-axis ``radius_m`` and total
    height ``height_m`` (vertical semi-axis height_m / 2) centred at ``center_enu`` (site ENU m).
    Porous: a LiDAR beam may pass through (``density`` = returns per metre inside)."""

    center_enu: np.ndarray
    radius_m: float
    height_m: float
    density: float = 2.0  # 1/m: mean number of foliage returns per metre of beam path inside
    reflectivity: int = 20


@dataclass(frozen=True, eq=False)
class Log:
    """A fallen log: a cylinder of ``radius_m`` with axis from ``p0_enu`` to ``p1_enu`` (site
    ENU m), lying on the ground."""

    p0_enu: np.ndarray
    p1_enu: np.ndarray
    radius_m: float
    reflectivity: int = 30


@dataclass(frozen=True, eq=False)
class Scene:
    """One forest plot. ``bounds`` = (e_min, e_max, n_min, n_max) site metres of the stocked
    area; ``lanes_north_m`` the strip-road centrelines (north m), ``corridor_half_width_m`` their
    clear half width."""

    seed: int
    origin_llh: tuple[float, float, float]
    terrain: Terrain
    stems: tuple[Stem, ...]
    shrubs: tuple[Shrub, ...]
    logs: tuple[Log, ...]
    bounds: tuple[float, float, float, float]
    lanes_north_m: tuple[float, ...] = field(default=(0.0,))
    corridor_half_width_m: float = 2.2
    ground_reflectivity: int = 15

    def stem(self, tree_id: int) -> Stem:
        """The stem with this id (KeyError if none)."""
        for s in self.stems:
            if s.tree_id == tree_id:
                return s
        raise KeyError(tree_id)


def crown_volumes(scene: Scene) -> tuple[Shrub, ...]:
    """The crowns as porous foliage ellipsoids (Shrub objects), derived from the stems alone:
    from the crown base to the top, about the axis there, of a radius growing with the tree
    (1-3 m). What a LiDAR sees of branches and needles; not part of the Scene API itself."""
    out = []
    for st in scene.stems:
        length = st.height_m - st.crown_base_m
        centre = st.axis_at(np.array([st.crown_base_m + 0.5 * length]))[0]
        radius = float(np.clip(0.08 * st.height_m + 0.02 * st.dbh_cm, 1.0, 3.0))
        out.append(Shrub(center_enu=centre, radius_m=radius, height_m=length, density=0.6,
                         reflectivity=18))
    return tuple(out)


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
