"""A ground height map of the site built from LiDAR scans as the vehicle drives.

A VLP-16 at about 1 m sees no ground within about 4 m of itself, so the ground under a stem
beside the path comes from earlier scans: each scan adds, per grid cell, a low quantile of the
heights of its points in that cell; a cell's ground is the median of what the scans gave it.
Frame: site ENU metres.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundConfig:
    cell_m: float = 1.0
    quantile: float = 0.1  # of the heights of a scan's points in one cell
    min_points: int = 5  # per cell and scan
    max_samples: int = 32  # per cell: the most recent scans kept
    search_cells: int = 2  # how far a query looks for a cell with data


_OFFSET = 1 << 31


def _keys(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """One int64 key per (i, j) cell, for fast 1-D grouping (it wraps: unique, not ordered)."""
    return (i + _OFFSET) * (1 << 32) + (j + _OFFSET)


def _key(i: int, j: int) -> int:
    """_keys of one cell, in Python ints (the same int64 value)."""
    k = ((i + _OFFSET) * (1 << 32) + (j + _OFFSET)) & ((1 << 64) - 1)
    return k - (1 << 64) if k >= 1 << 63 else k


def _dense_cells(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Cells of N points as (unique i, unique j, (N,) index of each point's cell) by a dense
    grid over their bounding box, without sorting; None when that box is too large."""
    i_lo, j_lo = int(i.min()), int(j.min())
    width = int(j.max()) - j_lo + 1
    size = (int(i.max()) - i_lo + 1) * width
    if size > 1 << 22:
        return None
    flat = (i - i_lo) * width + (j - j_lo)
    present = np.zeros(size, bool)
    present[flat] = True
    ids = np.flatnonzero(present)
    lookup = np.empty(size, np.int64)
    lookup[ids] = np.arange(len(ids))
    return ids // width + i_lo, ids % width + j_lo, lookup[flat]


def _window_range(
    grid: np.ndarray, k: int, ni: int, nj: int, any_nan: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) over each k x k block of ``grid`` ((ni + k - 1, nj + k - 1) -> (ni, nj)),
    NaN ignored (all NaN: NaN); ``any_nan``: NaN where any value of the block is NaN."""
    low, high = (np.minimum, np.maximum) if any_nan else (np.fmin, np.fmax)
    lo = low.reduce([grid[a : a + ni] for a in range(k)])
    hi = high.reduce([grid[a : a + ni] for a in range(k)])
    return (low.reduce([lo[:, a : a + nj] for a in range(k)]),
            high.reduce([hi[:, a : a + nj] for a in range(k)]))


class GroundMap:
    """Per-cell samples in ring buffers (one row per cell, the ``max_samples`` most recent scans'
    low quantiles); a cell's median is recomputed, for all cells asked at once, only when it
    got a new sample since it was last asked."""

    def __init__(self, config: GroundConfig | None = None) -> None:
        self.config = config or GroundConfig()
        self._row: dict[int, int] = {}  # cell key (_keys) -> row
        self._sorted_keys = np.zeros(0, np.int64)  # the same, as sorted arrays
        self._sorted_rows = np.zeros(0, np.int64)
        cap, m = 1024, self.config.max_samples
        self._buf = np.empty((cap, m))
        self._count = np.zeros(cap, np.int64)  # samples ever added per row
        self._median = np.full(cap, np.nan)
        self._dirty = np.zeros(cap, bool)

    def _rows(self, keys: np.ndarray, create: bool) -> np.ndarray:
        """Row per cell key (-1 where the cell has no data and ``create`` is false; with
        ``create`` the keys must be distinct). Looked up in the sorted key array."""
        sk = self._sorted_keys
        pos = np.searchsorted(sk, keys)
        hit = pos < len(sk)
        hit[hit] = sk[pos[hit]] == keys[hit]
        rows = np.full(len(keys), -1, np.int64)
        rows[hit] = self._sorted_rows[pos[hit]]
        if create and (new := np.flatnonzero(~hit)).size:
            n0 = len(self._row)
            rows[new] = np.arange(n0, n0 + len(new))
            self._row.update(zip(keys[new].tolist(), rows[new].tolist(), strict=True))
            order = np.argsort(keys[new])
            at = np.searchsorted(sk, keys[new][order])
            self._sorted_keys = np.insert(sk, at, keys[new][order])
            self._sorted_rows = np.insert(self._sorted_rows, at, rows[new][order])
            if n0 + len(new) > len(self._count):
                self._grow(n0 + len(new))
        return rows

    def _grow(self, need: int) -> None:
        cap = max(need, 2 * len(self._count))
        extra = cap - len(self._count)
        self._buf = np.concatenate([self._buf, np.empty((extra, self._buf.shape[1]))])
        self._count = np.concatenate([self._count, np.zeros(extra, np.int64)])
        self._median = np.concatenate([self._median, np.full(extra, np.nan)])
        self._dirty = np.concatenate([self._dirty, np.zeros(extra, bool)])

    def add_scan(self, xyz: np.ndarray) -> None:
        """Add one scan's points (N, 3), site ENU. Only their low quantile per cell is used, so
        stems, shrubs and logs above the ground barely move it."""
        if len(xyz) == 0:
            return
        c = self.config
        i = np.floor(xyz[:, 0] / c.cell_m).astype(np.int64)
        j = np.floor(xyz[:, 1] / c.cell_m).astype(np.int64)
        key, z = _keys(i, j), xyz[:, 2]
        # grouped by cell, heights ascending within a cell (which cell comes first and the order
        # of equal heights do not matter): a sort by height, then a stable radix sort by a
        # compact cell index where the scan's cells fit 16 bits (else one lexsort); ``counts``
        # the points of each cell in that order
        i_lo, j_lo = int(i.min()), int(j.min())
        width = int(j.max()) - j_lo + 1
        if (int(i.max()) - i_lo + 1) * width <= 1 << 16:
            cell = ((i - i_lo) * width + (j - j_lo)).astype(np.uint16)
            by_z = np.argsort(z)
            order = by_z[np.argsort(cell[by_z], kind="stable")]
            counts = np.bincount(cell)
            counts = counts[counts > 0]
        else:
            order = np.lexsort((z, key))
            ordered = key[order]
            counts = np.diff(np.flatnonzero(np.concatenate([[True], ordered[1:] != ordered[:-1],
                                                            [True]])))
        starts = np.cumsum(counts) - counts
        keep = counts >= c.min_points
        picks = order[starts[keep] + (counts[keep] * c.quantile).astype(np.int64)]
        rows = self._rows(key[order[starts[keep]]], create=True)  # unique: one sample per cell
        self._buf[rows, self._count[rows] % c.max_samples] = z[picks]
        self._count[rows] += 1
        self._dirty[rows] = True

    def _heights_of(self, rows: np.ndarray) -> np.ndarray:
        """Ground (m) of cell rows (-1: NaN): the median of each cell's samples (exactly
        statistics.median's), recomputed where the cell is dirty."""
        ok = rows >= 0
        dirty = np.unique(rows[ok][self._dirty[rows[ok]]])
        if dirty.size:
            m = self.config.max_samples
            n = np.minimum(self._count[dirty], m)
            vals = np.where(np.arange(m)[None, :] < n[:, None], self._buf[dirty], np.inf)
            vals.sort(axis=1)
            k = np.arange(len(dirty))
            mid = vals[k, n // 2]
            even = n % 2 == 0
            mid[even] = (vals[k[even], n[even] // 2 - 1] + mid[even]) / 2
            self._median[dirty] = mid
            self._dirty[dirty] = False
        out = np.full(len(rows), np.nan)
        out[ok] = self._median[rows[ok]]
        return out

    def _cell(self, cell: tuple[int, int]) -> float | None:
        """A cell's ground: the median of its scans' low quantiles (None: no data)."""
        row = self._row.get(_key(*cell))
        if row is None:
            return None
        if self._dirty[row]:
            n = min(int(self._count[row]), self.config.max_samples)
            self._median[row] = statistics.median(self._buf[row, :n].tolist())
            self._dirty[row] = False
        return float(self._median[row])

    def _wide(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """``height`` at the corner (i + 1, j + 1) x cell of each cell (i, j), NaN for None: the
        same arithmetic, with every cell of the searched squares looked up at once."""
        c = self.config
        east, north = (i + 1) * c.cell_m, (j + 1) * c.cell_m
        ci, cj = np.floor(east / c.cell_m).astype(np.int64), np.floor(north / c.cell_m).astype(
            np.int64)
        s = c.search_cells
        di, dj = (a.ravel() for a in np.meshgrid(np.arange(-s, s + 1), np.arange(-s, s + 1),
                                                  indexing="ij"))  # i outer, j inner
        ni, nj = ci[:, None] + di, cj[:, None] + dj
        h = self._heights_of(self._rows(_keys(ni.ravel(), nj.ravel()), False)).reshape(ni.shape)
        ring = np.maximum(np.abs(di), np.abs(dj))
        known = ~np.isnan(h)
        # per cell: the smallest ring with data (s + 1: none), and the known cells up to it
        radius = np.where(known, ring, s + 1).min(axis=1)
        sel = known & (ring <= radius[:, None])
        d = np.hypot((ni + 0.5) * c.cell_m - east[:, None], (nj + 0.5) * c.cell_m - north[:, None])
        w = 1.0 / (d + 0.25 * c.cell_m)
        wh = w * np.where(sel, h, 0.0)
        out = np.full(len(i), np.nan)
        count = sel.sum(axis=1)
        # the sums over each cell's selected entries in their order, rows with as many entries
        # at once (a row sum is np.sum of that row, so the result is the per-cell one's)
        for n in np.unique(count[count > 0]).tolist():
            rows = np.flatnonzero(count == n)
            picked = sel[rows]
            out[rows] = (np.sum(wh[rows][picked].reshape(-1, n), axis=1)
                         / np.sum(w[rows][picked].reshape(-1, n), axis=1))
        return out

    def height(self, east: float, north: float) -> float | None:
        """Ground height (m) at a point: the nearest cells with data, weighted by distance;
        None when no scan has covered the neighbourhood."""
        c = self.config
        ci, cj = int(np.floor(east / c.cell_m)), int(np.floor(north / c.cell_m))
        for radius in range(c.search_cells + 1):
            found = []
            for i in range(ci - radius, ci + radius + 1):
                for j in range(cj - radius, cj + radius + 1):
                    h = self._cell((i, j))
                    if h is not None:
                        d = np.hypot((i + 0.5) * c.cell_m - east, (j + 0.5) * c.cell_m - north)
                        found.append((d, h))
            if found:
                d, h = np.array(found).T
                w = 1.0 / (d + 0.25 * c.cell_m)
                return float(np.sum(w * h) / np.sum(w))
        return None

    #: how far (m) ``heights`` may round past the range of the cell grounds it averages; the
    #: span test widens its bounds by this
    SPAN_SLACK_M = 1e-3
    #: ``heights_in_span`` bounds the grounds on a grid only with this many points per cell of
    #: it (a window of 5 sweeps has about 12, one sweep about 3)
    SPAN_POINTS_PER_CELL = 6

    def heights_in_span(
        self, xyz: np.ndarray, low: float, high: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The points (N, 3) site ENU whose height above the ground is within [low, high] m:
        (their indices (K,), increasing; their ground (K,) m), bit for bit what
        ``heights`` and the test ``low <= z - ground <= high`` give, but ``heights`` runs only
        on the points that can pass. A point's ground is a weighted mean of the grounds of the
        cells (i0, j0)..(i0 + 1, j0 + 1) (bilinear) or, failing that, of some within 2 of
        (i0 + 1, j0 + 1) (``_wide``; its floor may give i0 there), or NaN (which fails the
        test), with i0 = floor(x / cell - 0.5) one of floor(x / cell) and the one before: so
        a point whose z is outside [low, high] plus the range of the grounds within 3 cells
        of floor(x / cell) cannot pass."""
        c = self.config
        east, north, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if len(z) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        # the cell of x / cell (heights' cell is this one or the one before)
        fi, fj = np.floor(east / c.cell_m), np.floor(north / c.cell_m)
        box = fi.min(), fi.max(), fj.min(), fj.max()
        size = (box[1] - box[0] + 7) * (box[3] - box[2] + 7)  # the grid below
        # the grid's cost goes with its cells, the saving with the points: with few points a
        # cell (a single sweep), or no dense grid for the box, every point
        if not np.isfinite(size) or size > 1 << 20 or len(z) < self.SPAN_POINTS_PER_CELL * size:
            candidates = None
        else:
            i_lo, j_lo = int(box[0]), int(box[2])
            ni, nj = int(box[1]) - i_lo + 1, int(box[3]) - j_lo + 1
            # the cells' grounds over the box grown by the search reach, NaN where unknown
            gi, gj = np.meshgrid(np.arange(i_lo - 3, i_lo + ni + 3),
                                 np.arange(j_lo - 3, j_lo + nj + 3), indexing="ij")
            grid = self._heights_of(self._rows(_keys(gi.ravel(), gj.ravel()), False))
            grid = grid.reshape(gi.shape)
            # per box cell, the range of the grounds within 3 cells each way (NaN: none known);
            # within 1 where those 3 x 3 are all known: the bilinear corners then always are
            lo, hi = _window_range(grid, 7, ni, nj)
            lo1, hi1 = _window_range(grid[2:-2, 2:-2], 3, ni, nj, any_nan=True)
            near = ~np.isnan(lo1)
            lo, hi = np.where(near, lo1, lo), np.where(near, hi1, hi)
            z_min = (lo + (low - self.SPAN_SLACK_M)).ravel()
            z_max = (hi + (high + self.SPAN_SLACK_M)).ravel()
            cell = fi.astype(np.int64)
            cell -= i_lo
            cell *= nj
            cell += fj.astype(np.int64)
            cell -= j_lo
            # NaN bounds compare false: no ground near, no point
            candidates = np.flatnonzero((z >= np.take(z_min, cell)) & (z <= np.take(z_max, cell)))
        if candidates is None:
            gz = self.heights(east, north)
            h = z - gz
            keep = np.flatnonzero((h >= low) & (h <= high))
            return keep, gz[keep]
        gz = self.heights(east[candidates], north[candidates])
        h = z[candidates] - gz
        inside = (h >= low) & (h <= high)
        return candidates[inside], gz[inside]

    def heights(self, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        """Ground under many points (m), bilinear between cell centres so it is continuous
        across cell borders; NaN where no ground is known. Lookups are per cell, not per point."""
        c = self.config
        u = np.asarray(east, float) / c.cell_m - 0.5
        v = np.asarray(north, float) / c.cell_m - 0.5
        i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        fu, fv = u - i0, v - j0
        if len(u) == 0:
            return np.full(0, np.nan)
        dense = _dense_cells(i0, j0)
        if dense is None:
            _, first, inverse = np.unique(_keys(i0, j0), return_index=True, return_inverse=True)
            ci, cj = i0[first], j0[first]
        else:
            ci, cj, inverse = dense
        total = np.zeros(len(u))
        weight = np.zeros(len(u))
        gu, gv = 1 - fu, 1 - fv
        offsets = ((0, 0), (1, 0), (0, 1), (1, 1))
        corner_h = self._heights_of(self._rows(np.concatenate(
            [_keys(ci + di, cj + dj) for di, dj in offsets]), False)).reshape(4, -1)
        for values, w in zip(corner_h, (gu * gv, fu * gv, gu * fv, fu * fv), strict=True):
            known = ~np.isnan(values)  # w >= 0
            # per cell, then per point: an unknown corner adds exact zeros (total and weight
            # start at +0.0 and never become -0.0, so x + 0.0 == x)
            total += w * np.take(np.where(known, values, 0.0), inverse)
            weight += w * np.take(known.astype(float), inverse)
        out = np.full(len(u), np.nan)
        good = weight > 1e-6
        np.divide(total, weight, out=out, where=good)
        missing = np.flatnonzero(~good)
        if len(missing):  # no neighbouring cell: fall back to the wider search
            _, first_m, inv_m = np.unique(
                _keys(i0[missing], j0[missing]), return_index=True, return_inverse=True
            )
            out[missing] = self._wide(i0[missing][first_m], j0[missing][first_m])[inv_m]
        return out
