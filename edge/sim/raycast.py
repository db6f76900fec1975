"""Vectorised ray casting against a Scene: terrain, stems, shrubs and logs.

Rays are given as origins ``o`` (N, 3) and unit directions ``d`` (N, 3) in site ENU metres,
grouped in columns of ``per_column`` consecutive rays that share (nearly) one origin and heading
(a LiDAR firing sequence). Culling is done per column against 2-D bounding circles, then every
surviving (ray, object) pair is intersected exactly. No Python loop runs per ray or per pair.

The result holds, per ray, the first surface hit (range m, a kind code, the object index, the
surface reflectivity and the cosine of the incidence angle) plus what a mixed pixel needs: the
stem whose silhouette the beam footprint straddles, the fraction of the footprint on it and the
range of the surface behind.

This module holds the result types (KIND_* codes, BeamModel, RayHits) and RayCaster: its column
culling and the assembly of the hits; the exact per-surface intersections are in
edge.sim.intersect (re-exported names ``_StemArrays``, ``_Outline``, ``_INF`` stay importable).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.sim.intersect import _INF, _StemArrays, _SurfaceIntersections
from edge.sim.intersect import _Outline as _Outline  # re-export (it lived here)
from edge.sim.scene import Scene, crown_volumes
from edge.sim.terrainraster import terrain_raster

KIND_NONE = 0
KIND_GROUND = 1
KIND_STEM = 2
KIND_SHRUB = 3
KIND_LOG = 4


@dataclass(frozen=True)
class BeamModel:
    """Beam footprint: ``exit_width_m`` at the window growing by ``divergence_rad`` (full
    angle) with range; horizontal values of the VLP-16 datasheet (12.7 mm, 3.0 mrad)."""

    exit_width_m: float = 0.0127
    divergence_rad: float = 0.003

    def half_width(self, r: np.ndarray) -> np.ndarray:
        return 0.5 * (self.exit_width_m + self.divergence_rad * r)


@dataclass(frozen=True, eq=False)
class RayHits:
    """Per-ray results (N,): ``t`` first-hit range (m, inf = none), ``kind`` (KIND_*),
    ``index`` object index within its kind (-1 none), ``reflectivity`` 0..100 of the surface,
    ``cos_inc`` |cos| of the incidence angle; mixed-pixel data: ``edge_t`` range of the stem
    surface whose silhouette the footprint straddles (inf none), ``edge_frac`` the footprint
    fraction on that stem (0..1), ``edge_refl`` its reflectivity, ``back_t`` range of the surface
    behind it (inf none), ``back_refl`` that surface's reflectivity; ``solid_t`` /
    ``solid_refl`` the first solid surface (anything but foliage), which a last return sees
    through undergrowth."""

    t: np.ndarray
    kind: np.ndarray
    index: np.ndarray
    reflectivity: np.ndarray
    cos_inc: np.ndarray
    edge_t: np.ndarray
    edge_frac: np.ndarray
    edge_refl: np.ndarray
    back_t: np.ndarray
    back_refl: np.ndarray
    solid_t: np.ndarray
    solid_refl: np.ndarray



class RayCaster(_SurfaceIntersections):
    """Casts rays into one scene; build once, call ``cast`` per chunk of rays."""

    def __init__(self, scene: Scene, *, max_range_m: float = 120.0,
                 beam: BeamModel | None = None, shrub_seed_rng: np.random.Generator | None = None,
                 n_samples: int = 6, n_refine: int = 5, crowns: bool = True) -> None:
        self.scene = scene
        self.max_range = float(max_range_m)
        self.beam = beam or BeamModel()
        self.rng = shrub_seed_rng or np.random.default_rng(0)
        self.n_samples = n_samples
        self.n_refine = n_refine
        self.stems = _StemArrays(scene)
        sh = scene.shrubs + (crown_volumes(scene) if crowns else ())
        self.sh_c = np.array([s.center_enu for s in sh]).reshape(-1, 3)
        self.sh_a = np.array([s.radius_m for s in sh])
        self.sh_b = np.array([s.height_m / 2 for s in sh])
        self.sh_density = np.array([s.density for s in sh])
        self.sh_refl = np.array([s.reflectivity for s in sh], dtype=np.float64)
        lg = scene.logs
        self.lg_p0 = np.array([g.p0_enu for g in lg]).reshape(-1, 3)
        self.lg_p1 = np.array([g.p1_enu for g in lg]).reshape(-1, 3)
        self.lg_r = np.array([g.radius_m for g in lg])
        self.lg_refl = np.array([g.reflectivity for g in lg], dtype=np.float64)
        # the steepest ground slope in reach, sampled (the analytic bound is loose), plus margin
        e0, e1, n0, n1 = scene.bounds
        ge, gn = scene.terrain.gradient(*np.meshgrid(
            np.linspace(e0 - max_range_m, e1 + max_range_m, 300),
            np.linspace(n0 - max_range_m, n1 + max_range_m, 300)))
        self.max_slope = float(np.hypot(ge, gn).max()) * 1.1 + 0.01
        self.amp_sum = float(np.sum(np.abs(scene.terrain.amp_m)))
        self.ground_grid = terrain_raster(scene.terrain, tuple(scene.bounds),
                                          max(150.0, self.max_range + 10.0))
        # culling circles of every object: stems, shrubs, logs in that order
        lg_c = 0.5 * (self.lg_p0[:, :2] + self.lg_p1[:, :2])
        lg_rad = 0.5 * np.linalg.norm(self.lg_p1[:, :2] - self.lg_p0[:, :2], axis=1) + self.lg_r
        self.obj_c = np.vstack([self.stems.circle_c, self.sh_c[:, :2], lg_c]).reshape(-1, 2)
        self.obj_r = np.concatenate([self.stems.circle_r, self.sh_a, lg_rad])
        st = self.stems
        lg_z = np.stack([self.lg_p0[:, 2], self.lg_p1[:, 2]], axis=1).reshape(-1, 2)
        self.obj_zmin = np.concatenate([
            st.base[:, 2] - 0.1, self.sh_c[:, 2] - self.sh_b, lg_z.min(axis=1) - self.lg_r])
        self.obj_zmax = np.concatenate([
            st.base[:, 2] + st.height, self.sh_c[:, 2] + self.sh_b, lg_z.max(axis=1) + self.lg_r])
        self.n_stems = len(scene.stems)
        self.n_shrubs = len(sh)  # undergrowth and crowns: foliage

    # ------------------------------------------------------------------ culling
    @staticmethod
    def _expand(start: np.ndarray, cnt: np.ndarray, cols: list, objs: list) -> None:
        """Append the column runs [start_j, start_j + cnt_j) of every object j."""
        total = int(cnt.sum())
        if total == 0:
            return
        objs.append(np.repeat(np.arange(len(cnt)), cnt))
        offset = np.repeat(start - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
        cols.append(np.arange(total) + offset)

    def _candidates(self, o: np.ndarray, d: np.ndarray, per_column: int):
        """(ray index, object index) pairs whose 2-D bounding circle a ray may reach.

        Columns are taken in windows of about one tenth of a rotation's worth of motion; within
        a window each object covers an interval of column headings (its bearing +/- its angular
        half width, widened by the origin's motion and the rays' heading spread), found by
        binary search in the monotonic (unwrapped) heading sequence."""
        n = len(o)
        ncol = n // per_column
        # each column's origin and heading: those of its middle ray (the culling margins below
        # hold the others: the origins' spread within a column is far below 0.02 m, and
        # ``spread`` bounds the headings' angle from the middle one)
        mid = per_column // 2
        oc = np.ascontiguousarray(o.reshape(ncol, per_column, 3)[:, mid, :2])
        dxy = d[:, :2].reshape(ncol, per_column, 2)
        hn = np.maximum(np.sqrt(dxy[..., 0] ** 2 + dxy[..., 1] ** 2), 1e-9)  # (C, per_column)
        u = dxy / hn[..., None]
        uc = np.ascontiguousarray(u[:, mid])
        spread = np.abs(u[..., 0] * uc[:, None, 1] - u[..., 1] * uc[:, None, 0]).max(axis=1)
        heading = np.unwrap(np.arctan2(uc[:, 1], uc[:, 0]))
        # a clockwise rotor makes headings decrease: flip them to increase
        sign = -1.0 if ncol > 1 and heading[-1] < heading[0] else 1.0
        phi = sign * heading
        phi = np.maximum.accumulate(phi)  # guard against tiny non-monotonic wiggles
        col_list, obj_list = [], []
        window = 2048
        for c0 in range(0, ncol, window):
            c1 = min(ncol, c0 + window)
            center = oc[c0:c1].mean(axis=0)
            move = float(np.max(np.linalg.norm(oc[c0:c1] - center, axis=1)))
            sp = float(np.arcsin(min(1.0, spread[c0:c1].max()))) + 0.003
            v = self.obj_c - center
            dist = np.hypot(v[:, 0], v[:, 1])
            reach = self.obj_r + move + 0.02
            within = dist - reach < self.max_range
            near = dist <= reach + 0.05
            half = np.where(near, np.pi, np.arcsin(np.clip(reach / np.maximum(dist, 1e-9), 0, 1)))
            half = np.where(near, np.pi, half + sp)
            bearing = sign * np.arctan2(v[:, 1], v[:, 0])
            ph = phi[c0:c1]
            lo_all = bearing - half
            # shift each interval by whole turns so it overlaps the window's heading span
            m_lo = int(np.floor((ph[0] - lo_all - 2 * half).min() / (2 * np.pi)))
            m_hi = int(np.ceil((ph[-1] - lo_all).max() / (2 * np.pi)))
            far = within & ~near
            for m in range(m_lo, m_hi + 1):
                lo = lo_all + 2 * np.pi * m
                i0 = np.searchsorted(ph, lo, side="left")
                i1 = np.searchsorted(ph, lo + 2 * half, side="right")
                cnt = np.where(far, np.maximum(i1 - i0, 0), 0)
                self._expand(i0 + c0, cnt, col_list, obj_list)
            cnt = np.where(within & near, c1 - c0, 0)
            self._expand(np.full(len(cnt), c0), cnt, col_list, obj_list)
        if not col_list:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        ci = np.concatenate(col_list)  # (no duplicates: intervals of one object never overlap)
        oj = np.concatenate(obj_list)
        # vertical culling, per ray: its height over the object's horizontal extent must overlap
        # the object's height range
        v = self.obj_c[oj] - oc[ci]
        along = v[:, 0] * uc[ci, 0] + v[:, 1] * uc[ci, 1]
        r = self.obj_r[oj]
        ta = np.maximum(along - r, 0.0)[:, None]
        tb = np.maximum(along + r, 0.0)[:, None]
        slope = (d[:, 2].reshape(ncol, per_column) / hn)[ci]  # (P, per_column)
        oz = o[:, 2].reshape(ncol, per_column)[ci]
        za = oz + slope * ta
        zb = oz + slope * tb
        keep = (np.maximum(za, zb) >= self.obj_zmin[oj, None]) & (
            np.minimum(za, zb) <= self.obj_zmax[oj, None]
        )
        rays = (ci[:, None] * per_column + np.arange(per_column)[None, :])[keep]
        objs = np.broadcast_to(oj[:, None], keep.shape)[keep]
        return rays, objs


    # ------------------------------------------------------------------ all together
    def cast(self, o: np.ndarray, d: np.ndarray, per_column: int = 16) -> RayHits:
        """Cast N rays (N a multiple of ``per_column``); see RayHits."""
        n = len(o)
        t_g = self._ground(o, d)
        best_t = t_g.copy()
        kind = np.where(np.isfinite(t_g), KIND_GROUND, KIND_NONE).astype(np.int8)
        index = np.full(n, -1, dtype=np.int32)
        refl = np.full(n, float(self.scene.ground_reflectivity))
        rays, objs = self._candidates(o, d, per_column)
        ns, nsh = self.n_stems, self.n_shrubs
        is_stem = objs < ns
        is_shrub = (objs >= ns) & (objs < ns + nsh)
        is_log = objs >= ns + nsh
        normal_stem = np.zeros((n, 2))

        # stems: first and (for mixed pixels) straddled silhouettes
        sr, sj = rays[is_stem], objs[is_stem]
        edge_t = np.full(n, _INF)
        edge_frac = np.zeros(n)
        edge_refl = np.zeros(n)
        edge_j = np.full(n, -1, dtype=np.int64)
        stem_t_sorted = None
        if sr.size:
            t_hit, tc, margin, nrm = self._stem_pairs(o, d, sr, sj)
            # the nearest stem hit per ray
            order = np.lexsort((t_hit, sr))
            sr_o, t_o, sj_o, nrm_o = sr[order], t_hit[order], sj[order], nrm[order]
            first = np.ones(len(sr_o), dtype=bool)
            first[1:] = sr_o[1:] != sr_o[:-1]
            fr, ft, fj, fn = sr_o[first], t_o[first], sj_o[first], nrm_o[first]
            better = ft < best_t[fr]
            best_t[fr] = np.where(better, ft, best_t[fr])
            kind[fr] = np.where(better, KIND_STEM, kind[fr])
            index[fr] = np.where(better, fj, index[fr])
            refl[fr] = np.where(better, self.stems.refl[fj], refl[fr])
            normal_stem[fr] = np.where(better[:, None], fn, normal_stem[fr])
            # footprint straddling a silhouette: |margin| < half width at that range
            r_edge = np.where(np.isfinite(t_hit), t_hit, tc)
            w = self.beam.half_width(np.maximum(r_edge, 0.0))
            frac = np.clip((margin + w) / (2 * w), 0.0, 1.0)
            straddle = (frac > 0.0) & (frac < 1.0) & (r_edge > 0)
            if straddle.any():
                er, et, ef, ej = sr[straddle], r_edge[straddle], frac[straddle], sj[straddle]
                order = np.lexsort((et, er))
                er, et, ef, ej = er[order], et[order], ef[order], ej[order]
                first = np.ones(len(er), dtype=bool)
                first[1:] = er[1:] != er[:-1]
                er, et, ef, ej = er[first], et[first], ef[first], ej[first]
                edge_t[er], edge_frac[er], edge_j[er] = et, ef, ej
                edge_refl[er] = self.stems.refl[ej]
            stem_t_sorted = (sr, t_hit, sj)

        # logs (solid), then shrubs (foliage: the solid surface behind is kept for last returns)
        solid_t = solid_refl = None
        for mask, fn_pairs, k, refl_arr, off in (
            (is_log, self._log_pairs, KIND_LOG, self.lg_refl, ns + nsh),
            (is_shrub, self._shrub_pairs, KIND_SHRUB, self.sh_refl, ns),
        ):
            if k == KIND_SHRUB:
                solid_t, solid_refl = best_t.copy(), refl.copy()
            rr, jj = rays[mask], objs[mask] - off
            if rr.size == 0:
                continue
            tt = fn_pairs(o, d, rr, jj)
            order = np.lexsort((tt, rr))
            rr, tt, jj = rr[order], tt[order], jj[order]
            first = np.ones(len(rr), dtype=bool)
            first[1:] = rr[1:] != rr[:-1]
            rr, tt, jj = rr[first], tt[first], jj[first]
            better = tt < best_t[rr]
            best_t[rr] = np.where(better, tt, best_t[rr])
            kind[rr] = np.where(better, k, kind[rr])
            index[rr] = np.where(better, jj, index[rr])
            refl[rr] = np.where(better, refl_arr[jj], refl[rr])

        # background behind a straddled stem: the nearest surface other than that stem
        back_t = np.full(n, _INF)
        back_refl = np.zeros(n)
        has_edge = np.isfinite(edge_t)
        if has_edge.any():
            # primary is not the edge stem: the primary is the background (if behind the stem)
            not_self = has_edge & ~((kind == KIND_STEM) & (index == edge_j))
            back_t[not_self] = best_t[not_self]
            back_refl[not_self] = refl[not_self]
            self_hit = has_edge & ~not_self
            if self_hit.any() and stem_t_sorted is not None:
                # recompute the best surface excluding that stem: other stems, ground, shrubs, logs
                sr, t_hit, sj = stem_t_sorted
                alt = np.full(n, _INF)
                alt_refl = np.zeros(n)
                keep = self_hit[sr] & (sj != edge_j[sr]) & np.isfinite(t_hit)
                if keep.any():
                    kr, kt, kj = sr[keep], t_hit[keep], sj[keep]
                    order = np.lexsort((kt, kr))[::-1]  # the nearest written last: it wins
                    alt[kr[order]] = kt[order]
                    alt_refl[kr[order]] = self.stems.refl[kj[order]]
                g_better = t_g < alt
                alt = np.where(g_better, t_g, alt)
                alt_refl = np.where(g_better, float(self.scene.ground_reflectivity), alt_refl)
                back_t[self_hit] = alt[self_hit]
                back_refl[self_hit] = alt_refl[self_hit]
            in_front = back_t < edge_t
            back_t[in_front] = _INF  # something occludes the stem edge: no mixing
            edge_t[in_front] = _INF

        # incidence cosines
        cos_inc = np.full(n, 0.7)
        gsel = kind == KIND_GROUND
        if gsel.any():
            p = o[gsel] + best_t[gsel, None] * d[gsel]
            nrm = self.scene.terrain.normal(p[:, 0].astype(np.float32), p[:, 1].astype(np.float32))
            dg = d[gsel]
            cos_inc[gsel] = np.abs(
                nrm[:, 0] * dg[:, 0] + nrm[:, 1] * dg[:, 1] + nrm[:, 2] * dg[:, 2]
            )
        ssel = kind == KIND_STEM
        if ssel.any():
            cos_inc[ssel] = np.abs(np.einsum("ij,ij->i", normal_stem[ssel], d[ssel, :2]))
        return RayHits(
            t=best_t, kind=kind, index=index, reflectivity=refl, cos_inc=cos_inc,
            edge_t=edge_t, edge_frac=edge_frac, edge_refl=edge_refl,
            back_t=back_t, back_refl=back_refl,
            solid_t=best_t.copy() if solid_t is None else solid_t,
            solid_refl=refl.copy() if solid_refl is None else solid_refl,
        )
