"""The synthetic forest plot's objects: terrain, stems, undergrowth, fallen logs and the Scene.

Frames: site ENU metres (east x, north y, up z) on the tangent plane at ``Scene.origin_llh``;
angles in radians unless a name says ``_deg``; heights of a stem are metres above its base.
Plain frozen dataclasses with their geometry (terrain height and normals, stem outline, taper and
tape girth, crown volumes); edge.sim.scene generates them (``make_scene``) and re-exports them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull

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
