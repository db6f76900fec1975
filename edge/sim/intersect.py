"""Exact ray-surface intersections for the scene ray caster (edge.sim.raycast).

Rays are origins ``o`` (N, 3) and unit directions ``d`` (N, 3) in site ENU metres; each routine
takes (ray index, object index) pairs and returns, per pair, the range t (m along the ray, inf =
miss) of the first crossing: terrain (Newton on the height field), stems (the outline radius of
the leaning, tapered, harmonic and buttressed stem, bracketed and bisected in float32), shrubs and
crowns (porous ellipsoids, an exponential penetration depth) and logs (finite cylinders).
``_StemArrays`` packs the stems' parameters for that vectorised evaluation.
"""

from __future__ import annotations

import numpy as np

from edge.sim.scene import Scene
from edge.sim.terrainraster import TerrainRaster

_INF = np.inf


class _StemArrays:
    """The stems' parameters packed into arrays (S, ...) for vectorised evaluation."""

    def __init__(self, scene: Scene) -> None:
        stems = scene.stems
        s = len(stems)
        kmax = max((len(st.harmonic_k) for st in stems), default=1)
        self.base = np.array([st.base_enu for st in stems]).reshape(s, 3)
        self.lean = np.array([st.lean_vector for st in stems]).reshape(s, 2)
        self.height = np.array([st.height_m for st in stems])
        self.r_bh = np.array([st.r_bh_m for st in stems])
        self.taper_exp = np.array([st.taper_exp for st in stems])
        self.k = np.zeros((s, kmax), dtype=np.float32)
        self.amp = np.zeros((s, kmax), dtype=np.float32)
        self.phase = np.zeros((s, kmax), dtype=np.float32)
        for i, st in enumerate(stems):
            n = len(st.harmonic_k)
            self.k[i, :n] = st.harmonic_k
            self.amp[i, :n] = st.harmonic_amp
            self.phase[i, :n] = st.harmonic_phase
        f32 = np.float32
        self.buttress = np.array([st.buttress for st in stems], dtype=f32)
        self.bscale = np.array([st.buttress_scale_m for st in stems], dtype=f32)
        self.n_roots = np.array([st.n_roots for st in stems], dtype=f32)
        self.roots_phase = np.array([st.roots_phase for st in stems], dtype=f32)
        self.height32 = np.array([st.height_m for st in stems], dtype=f32)
        self.r_bh32 = np.array([st.r_bh_m for st in stems], dtype=f32)
        self.taper32 = np.array([st.taper_exp for st in stems], dtype=f32)
        self.refl = np.array([st.reflectivity for st in stems], dtype=np.float64)
        self.r_max = np.array([float(st.max_radius(np.array(0.0))) for st in stems])
        # 2-D bounding circle of the whole (leaning) stem, for column culling
        top = self.base[:, :2] + self.lean * self.height[:, None]
        self.circle_c = 0.5 * (self.base[:, :2] + top)
        self.circle_r = 0.5 * np.linalg.norm(top - self.base[:, :2], axis=1) + self.r_max

    def radius(self, idx: np.ndarray, theta: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Outline radius (m) of stems ``idx`` at polar angle theta and height h (all (M,))."""
        return self.outline(idx)(theta, h)

    def outline(self, idx: np.ndarray) -> _Outline:
        """The outlines of stems ``idx`` (M,), their parameters gathered once for repeated
        evaluation."""
        return _Outline(self, idx)


class _Outline:
    """Outline radius of M given stems, evaluated in float32 (its transcendentals are many
    times faster than float64's; 1e-7 m is plenty). ``theta``, ``h``: (M,) or (M, S)."""

    def __init__(self, st: _StemArrays, idx: np.ndarray) -> None:
        self.top = st.height32[idx]
        self.taper = st.taper32[idx]
        self.r_bh = st.r_bh32[idx]
        self.amp = st.amp[idx]
        self.k = st.k[idx]
        self.phase = st.phase[idx]
        self.buttress = st.buttress[idx]
        self.bscale = st.bscale[idx]
        self.n_roots = st.n_roots[idx]
        self.roots_phase = st.roots_phase[idx]

    def __call__(self, theta: np.ndarray, h: np.ndarray) -> np.ndarray:
        theta = theta.astype(np.float32)
        h = h.astype(np.float32)
        col = (slice(None),) + (None,) * (theta.ndim - 1)  # broadcast (M,) params over samples
        hh = np.clip(h, 0.0, None)
        top = self.top[col]
        rel = np.clip((top - hh) / (top - np.float32(1.3)), 0.0, None)
        taper = rel ** self.taper[col]
        harm = self.amp[col] * np.cos(self.k[col] * (theta[..., None] - self.phase[col]))
        shape = 1.0 + harm.sum(axis=-1)
        swell = self.buttress[col] * np.exp(-hh / self.bscale[col])
        lobes = np.cos(self.n_roots[col] * (theta - self.roots_phase[col]))
        r = self.r_bh[col] * taper * shape * (1.0 + swell * (1.0 + 0.5 * lobes))
        return np.where(h < 0.0, np.float32(0.0), r)


class _SurfaceIntersections:
    """The per-surface intersection routines of RayCaster (a mixin: RayCaster's ``__init__``
    sets the arrays they read)."""

    scene: Scene
    max_range: float
    rng: np.random.Generator
    n_samples: int
    n_refine: int
    stems: _StemArrays
    sh_c: np.ndarray
    sh_a: np.ndarray
    sh_b: np.ndarray
    sh_density: np.ndarray
    lg_p0: np.ndarray
    lg_p1: np.ndarray
    lg_r: np.ndarray
    max_slope: float
    amp_sum: float
    ground_grid: TerrainRaster

    # ------------------------------------------------------------------ surfaces
    def _ground(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """First intersection range with the terrain (inf where none within max range): Newton
        from the tangent plane under the origin, then a sampled check for a nearer crossing."""
        terr = self.scene.terrain
        grid = self.ground_grid          # height and gradient lookups (TerrainRaster)
        n = len(o)
        t_out = np.full(n, _INF)
        hxy = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        may = d[:, 2] < self.max_slope * hxy
        # the ground lies below the plane part plus the sum of the undulation amplitudes: a ray
        # that starts above that envelope and climbs faster than the plane never meets it
        env = terr.slope_e * o[:, 0] + terr.slope_n * o[:, 1] - terr.offset_m + self.amp_sum
        climbs = d[:, 2] >= terr.slope_e * d[:, 0] + terr.slope_n * d[:, 1]
        may &= ~(climbs & (o[:, 2] > env))
        idx = np.nonzero(may)[0]
        if idx.size == 0:
            return t_out
        # float32 from here (1e-5 m is plenty)
        oo, dd = o[idx].astype(np.float32), d[idx].astype(np.float32)
        h0, ge, gn = grid.height_and_gradient(oo[:, 0], oo[:, 1])
        den = ge * dd[:, 0] + gn * dd[:, 1] - dd[:, 2]
        t = np.where(den > 1e-6, (oo[:, 2] - h0) / np.maximum(den, 1e-6), self.max_range)
        t = np.clip(t, 0.0, self.max_range)

        def newton(t: np.ndarray, oo: np.ndarray, dd: np.ndarray, steps: int) -> np.ndarray:
            t = t.copy()
            act = np.arange(len(t))
            ta = t.copy()
            ox, oy, oz = (np.ascontiguousarray(oo[:, k]) for k in range(3))
            dx, dy, dz = (np.ascontiguousarray(dd[:, k]) for k in range(3))
            for _ in range(steps):
                h, ge, gn = grid.height_and_gradient(ox + ta * dx, oy + ta * dy)
                f = oz + ta * dz - h
                fp = dz - ge * dx - gn * dy
                ok = np.abs(fp) > 1e-9
                step = np.where(ok, f / np.where(ok, fp, 1.0), 0.0)
                tn = np.clip(ta - step, 0.0, 2 * self.max_range)
                t[act] = tn
                # converged, or beyond the range (no hit that matters): stop iterating
                keep = np.flatnonzero((np.abs(step) > 1e-4) & (tn < 1.5 * self.max_range)
                                      & (tn > 0.0))
                if keep.size == 0:
                    break
                act, ta = act[keep], tn[keep]
                ox, oy, oz, dx, dy, dz = (a[keep] for a in (ox, oy, oz, dx, dy, dz))
            return t

        t = newton(t, oo, dd, 6)
        f = oo[:, 2] + t * dd[:, 2] - grid.height(oo[:, 0] + t * dd[:, 0], oo[:, 1] + t * dd[:, 1])
        # (the raster's bilinear weights are quantised: the looked-up height may step by up
        # to slope x cell / 32 between neighbouring ranges, so Newton settles within that)
        tol = 2e-3 + 1.5 * self.max_slope * grid.res / 32.0
        good = (np.abs(f) < tol) & (t > 0) & (t <= self.max_range)
        # a bump in front of the Newton root: sample the ray, re-solve the few that cross earlier
        far = np.nonzero(good & (t > 8.0))[0]
        if far.size:
            frac = np.linspace(0.2, 0.9, 4)
            ts = t[far, None] * frac[None, :]
            g = oo[far, 2, None] + ts * dd[far, 2, None] - grid.height(
                oo[far, 0, None] + ts * dd[far, 0, None], oo[far, 1, None] + ts * dd[far, 1, None])
            below = g < 0
            has = below.any(axis=1)
            if has.any():
                fi = far[has]
                j = np.argmax(below[has], axis=1)
                rows = np.arange(len(fi))
                hi = ts[has][rows, j]
                lo = np.where(j > 0, ts[has][rows, np.maximum(j - 1, 0)], 0.0)
                for _ in range(12):
                    mid = 0.5 * (lo + hi)
                    gm = oo[fi, 2] + mid * dd[fi, 2] - grid.height(
                        oo[fi, 0] + mid * dd[fi, 0], oo[fi, 1] + mid * dd[fi, 1])
                    neg = gm < 0
                    hi = np.where(neg, mid, hi)
                    lo = np.where(neg, lo, mid)
                t[fi] = newton(hi, oo[fi], dd[fi], 2)
        t_out[idx] = np.where(good, t.astype(np.float64), _INF)
        return t_out

    def _stem_pairs(self, o, d, rays, sidx):
        """Exact ray-stem intersections; returns hit range (inf = miss), closest-approach range,
        the margin (outline radius minus the ray's distance from the axis there, m) and the
        horizontal outward normal at the hit.

        In the stem's frame the ray's horizontal offset from the (leaning) axis at its own
        height is linear in the range t: q(t) = q0 + t q1. The first t where |q| meets the
        outline is bracketed by samples between the bounding cylinder's entry and the closest
        approach, then bisected."""
        st = self.stems
        oo, dd = o[rays], d[rays]
        base = st.base[sidx]
        lean = st.lean[sidx]
        dz0 = oo[:, 2] - base[:, 2]
        q0x = oo[:, 0] - base[:, 0] - dz0 * lean[:, 0]
        q0y = oo[:, 1] - base[:, 1] - dz0 * lean[:, 1]
        q1x = dd[:, 0] - dd[:, 2] * lean[:, 0]
        q1y = dd[:, 1] - dd[:, 2] * lean[:, 1]
        a = np.maximum(q1x * q1x + q1y * q1y, 1e-12)
        tc = -(q0x * q1x + q0y * q1y) / a
        qcx, qcy = q0x + tc * q1x, q0y + tc * q1y
        dmin = np.sqrt(qcx * qcx + qcy * qcy)
        outline = st.outline(sidx)
        rc = outline(np.arctan2(qcy, qcx), dz0 + tc * dd[:, 2])
        margin = rc - dmin
        rb = st.r_max[sidx]
        half = np.sqrt(np.maximum(rb**2 - dmin**2, 0.0) / a)
        t_in = np.maximum(tc - half, 0.0)
        t_hit = np.full(len(rays), _INF)
        normal = np.zeros((len(rays), 2))
        m = np.nonzero((dmin < rb) & (tc > 0))[0]
        if m.size:
            om = st.outline(sidx[m])
            ax, ay, bx, by = q0x[m], q0y[m], q1x[m], q1y[m]
            z0, dz = dz0[m], dd[m, 2]

            def g(t: np.ndarray) -> np.ndarray:
                """|q(t)| - outline radius: <= 0 inside the stem; t (M,) or (M, S)."""
                ex = (slice(None),) + (None,) * (t.ndim - 1)
                qx, qy = ax[ex] + t * bx[ex], ay[ex] + t * by[ex]
                return np.sqrt(qx * qx + qy * qy) - om(np.arctan2(qy, qx), z0[ex] + t * dz[ex])

            frac = np.linspace(0.0, 1.0, self.n_samples)
            ts = t_in[m, None] + (tc[m] - t_in[m])[:, None] * frac[None, :]  # (M, S)
            neg = g(ts) <= 0
            has = neg.any(axis=1)
            j = np.argmax(neg, axis=1)
            rows = np.arange(len(m))
            hi = ts[rows, j]
            lo = ts[rows, np.maximum(j - 1, 0)]
            for _ in range(self.n_refine):
                mid = 0.5 * (lo + hi)
                ins = g(mid) <= 0
                hi = np.where(ins, mid, hi)
                lo = np.where(ins, lo, mid)
            t_final = np.where(j == 0, hi, 0.5 * (lo + hi))
            t_hit[m] = np.where(has, t_final, _INF)
            nx, ny = ax + t_final * bx, ay + t_final * by
            nn = np.maximum(np.sqrt(nx * nx + ny * ny), 1e-9)
            normal[m, 0] = nx / nn
            normal[m, 1] = ny / nn
        return t_hit, tc, margin, normal

    def _shrub_pairs(self, o, d, rays, j):
        """Porous ellipsoids: a return at an exponential depth inside (density per metre), or
        none when the beam passes through."""
        c = self.sh_c[j]
        scale = np.column_stack([self.sh_a[j], self.sh_a[j], self.sh_b[j]])
        oo = (o[rays] - c) / scale
        dd = d[rays] / scale
        a = np.einsum("ij,ij->i", dd, dd)
        b = np.einsum("ij,ij->i", oo, dd)
        cc = np.einsum("ij,ij->i", oo, oo) - 1.0
        disc = b * b - a * cc
        ok = disc > 0
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        t0 = np.maximum(t0, 0.0)
        depth = self.rng.exponential(1.0, len(rays)) / self.sh_density[j]
        t = t0 + depth
        hit = ok & (t1 > 0) & (t < t1)
        return np.where(hit, t, _INF)

    def _log_pairs(self, o, d, rays, j):
        """Finite cylinders (no end caps: the ends are small)."""
        p0, p1 = self.lg_p0[j], self.lg_p1[j]
        axis = p1 - p0
        length = np.linalg.norm(axis, axis=1)
        u = axis / length[:, None]
        oo = o[rays] - p0
        dd = d[rays]
        dp = dd - np.einsum("ij,ij->i", dd, u)[:, None] * u
        op = oo - np.einsum("ij,ij->i", oo, u)[:, None] * u
        a = np.maximum(np.einsum("ij,ij->i", dp, dp), 1e-12)
        b = np.einsum("ij,ij->i", op, dp)
        c = np.einsum("ij,ij->i", op, op) - self.lg_r[j] ** 2
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        s = np.einsum("ij,ij->i", oo + t[:, None] * dd, u)
        hit = (disc > 0) & (t > 0) & (s >= 0) & (s <= length)
        return np.where(hit, t, _INF)
