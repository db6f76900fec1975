"""Stems: candidate pixels per stem from their sphere-chain boxes, trimmed per image row to
what may meet the stem's bounding cylinder (an undistorted lens only)."""

from __future__ import annotations

from typing import Any

import numpy as np


class StemSpansMixin:
    """Candidate pixel spans of stems (``_row_spans``, ``_trim_rows``).

    Mixed into ``CameraRenderer`` (through ``StemsMixin``).
    """

    def _row_spans(self, sb: np.ndarray, good: np.ndarray, r_cyl: np.ndarray, axes: np.ndarray,
                   bases: np.ndarray, o: np.ndarray, R: np.ndarray
                   ) -> list[tuple[Any, Any, tuple[int, int, int, int]]]:
        """Candidate pixels of M stems at once from their sphere boxes ``sb`` (M, K, 4) where
        ``good`` (M, K): per stem and image row, the hull of the boxes of the spheres that
        cover the row, with the largest outline-radius bound ``r_cyl`` (M, K) of those
        spheres (a pixel where the stem is hit at some height lies in the box of the sphere
        around that height); with an undistorted lens trimmed to what may meet the bounding
        cylinder of that radius (``_trim_rows``). Returns per stem (flat pixel indices in
        row-major order, radius bound at each, the boxes' bounding box), or (None, None, _)
        without good boxes."""
        m = sb.shape[0]
        h, w = self._h, self._w
        out: list[tuple[Any, Any, tuple[int, int, int, int]]] = [(None, None, (0, 0, 0, 0))] * m
        jj, ii = np.nonzero(good)
        if jj.size == 0:
            return out
        bx = sb[jj, ii]
        n_rows = bx[:, 3] - bx[:, 1]
        owner = np.repeat(np.arange(bx.shape[0]), n_rows)
        start = np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
        key = (jj * h + bx[:, 1])[owner] + (np.arange(owner.size) - start)   # stem x row
        lo = np.full(m * h, w, np.int64)
        hi = np.zeros(m * h, np.int64)
        rr = np.zeros(m * h, np.float32)
        np.minimum.at(lo, key, bx[owner, 0])
        np.maximum.at(hi, key, bx[owner, 2])
        np.maximum.at(rr, key, r_cyl[jj, ii].astype(np.float32)[owner])
        sel = np.flatnonzero(hi > lo)                        # (stem, row) pairs with pixels
        stem, row = sel // h, sel % h
        lo, hi, rr = lo[sel], hi[sel], rr[sel]
        if self._pinhole:
            # each stem's frame across its axis in the camera frame: e1 from the axis towards
            # the camera, e2 = u x e1, and the camera's distance from the axis
            wv = o[None, :] - bases
            wp = wv - np.einsum("ij,ij->i", wv, axes)[:, None] * axes
            dist = np.linalg.norm(wp, axis=1)
            e1 = wp / np.maximum(dist, 1e-12)[:, None]
            e2 = np.cross(axes, e1)
            lo, hi = self._trim_rows(row, lo, hi, rr.astype(np.float64), (e1 @ R)[stem],
                                     (e2 @ R)[stem], dist[stem])
        n = hi - lo
        first = (row * w + lo) - (np.cumsum(n) - n)
        flat = np.repeat(first, n) + np.arange(int(n.sum()))
        r_pix = np.repeat(rr, n)
        ends = np.cumsum(np.bincount(stem, n, m).astype(np.int64))
        big = np.iinfo(np.int64).max
        x0 = np.where(good, sb[..., 0], big).min(axis=1)
        y0 = np.where(good, sb[..., 1], big).min(axis=1)
        x1 = np.where(good, sb[..., 2], -1).max(axis=1)
        y1 = np.where(good, sb[..., 3], -1).max(axis=1)
        for j in np.flatnonzero(good.any(axis=1)).tolist():
            a, b = (int(ends[j - 1]) if j else 0), int(ends[j])
            out[j] = (flat[a:b], r_pix[a:b], (int(x0[j]), int(y0[j]), int(x1[j]), int(y1[j])))
        return out

    def _trim_rows(self, v: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: np.ndarray,
                   e1c: np.ndarray, e2c: np.ndarray, dist: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Pixel spans [lo, hi) of image rows ``v`` (N,) (undistorted lens only) trimmed at
        both ends to what may pass ``_cast_stems``' bounding-cylinder test (radius ``r`` (N,)
        m) with a hit in front of the camera; ``e1c``, ``e2c`` (N, 3) and ``dist`` (N,) m
        give each row's stem (see ``_row_spans``). Returns the trimmed spans (hi >= lo).

        Across the axis a ray d meets the cylinder iff |d.e2| sqrt(c0 - r^2) < |d.e1| r (c0 =
        dist^2): between two planes through the camera, with unit normals n1, n2; the hit is
        in front only if d.e1 < 0. Along a row of a pinhole camera n.d is linear in u, so the
        pixels where both n1.d and n2.d exceed a margin (of the same sign), or d.e1 does, form
        intervals; they are cut off the span's ends. The margin (2 mrad on unit rays) covers
        the float32 rounding of the per-pixel test, so a cut pixel would have produced no hit.
        """
        cal = self.calib
        m = 2e-3 * self._ray_norm_max                     # n.d > m |d| for every pixel ray
        live = dist > 1e-6
        inv = 1.0 / np.where(live, dist, 1.0)
        s = np.sqrt(np.maximum(dist * dist - r * r, 0.0)) * inv
        rn = r * inv
        yv = (v - cal.cy) / cal.fy
        lo_f, hi_f = lo.astype(np.float64), hi.astype(np.float64)

        def cut(nrm: np.ndarray, sign: float) -> tuple[np.ndarray, np.ndarray]:
            """Open u-interval per row where sign * nrm.d > m."""
            beta = nrm[:, 0] * (sign / cal.fx)
            alpha = (nrm[:, 2] - nrm[:, 0] * (cal.cx / cal.fx) + nrm[:, 1] * yv) * sign
            with np.errstate(divide="ignore", invalid="ignore"):
                root = (m - alpha) / beta
            inside = alpha > m                            # beta == 0: all or nothing
            c = np.where(beta > 0, root, np.where((beta < 0) | inside, -np.inf, np.inf))
            d = np.where(beta < 0, root, np.where((beta > 0) | inside, np.inf, -np.inf))
            return c, d

        n1 = s[:, None] * e2c - rn[:, None] * e1c
        n2 = s[:, None] * e2c + rn[:, None] * e1c
        spans = []
        for sign in (1.0, -1.0):                           # both beyond the planes' margin
            c1, d1 = cut(n1, sign)
            c2, d2 = cut(n2, sign)
            spans.append((np.maximum(c1, c2), np.minimum(d1, d2)))
        spans.append(cut(e1c, 1.0))                        # hits behind the camera
        for c, d in spans:
            # the pixels u with c < u < d are cut when they reach an end of the span
            first_in = np.clip(np.floor(c + 0.01) + 1.0, -1.0, self._w + 1.0)
            last_in = np.clip(np.ceil(d - 0.01) - 1.0, -2.0, self._w + 0.0)
            ok = live & (first_in <= last_in)
            left = ok & (first_in <= lo_f) & (last_in >= lo_f)
            right = ok & (last_in >= hi_f - 1) & (first_in <= hi_f - 1)
            all_cut = left & right
            lo_f = np.where(left, last_in + 1.0, lo_f)
            hi_f = np.where(right & ~left, first_in, hi_f)
            hi_f = np.where(all_cut, lo_f, hi_f)
        return lo_f.astype(np.int64), np.maximum(hi_f, lo_f).astype(np.int64)
