"""A ground height map of the site built from LiDAR scans as the vehicle drives.

A VLP-16 at about 1 m sees no ground within about 4 m of itself, so the ground under a stem
beside the path comes from earlier scans. Each scan adds, per grid cell, the median height of its
lowest layer of points in that cell (within ``layer_m`` of the lowest; a stem or a shrub puts far
more points in a cell than the ground around it does, so any fixed quantile of the cell's heights
lands on them), leaving out points higher above the LiDAR than ``max_slope`` times their
distance (no ground that steep: crowns, upper stems). A cell's ground is a low quantile of what
the scans gave it (a scan that saw the ground past a stem beats one that saw only the stem), at
most ``max_step_m`` above the mean of two opposite neighbours' (the lowest such pair: on a
plane slope every pair's mean is the cell's own ground; a stem or a shrub hides the ground of
the cells it stands in and shadows from every scan, and their samples are the stem's or the
shrub's, up to metres above the ground, where the neighbours on the other sides see the ground
around it). Frame: site ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundConfig:
    cell_m: float = 1.0
    layer_m: float = 0.15  # a scan's sample: the median of a cell's points this near its lowest
    min_points: int = 5  # per cell and scan
    max_slope: float = 0.3  # points above the LiDAR by more than this x distance are not ground
    max_samples: int = 32  # per cell: the most recent scans kept
    sample_quantile: float = 0.1  # a cell's ground: this quantile of its scans' samples
    search_cells: int = 2  # how far a query looks for a cell with data
    max_step_m: float = 0.15  # a cell's ground is at most this above its neighbours' (module doc)


_OFFSET = 1 << 31


def _keys(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """One int64 key per (i, j) cell, for fast 1-D grouping (it wraps: unique, not ordered)."""
    return (i + _OFFSET) * (1 << 32) + (j + _OFFSET)


def _key(i: int, j: int) -> int:
    """_keys of one cell, in Python ints (the same int64 value)."""
    k = ((i + _OFFSET) * (1 << 32) + (j + _OFFSET)) & ((1 << 64) - 1)
    return k - (1 << 64) if k >= 1 << 63 else k


def _cells_of(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (i, j) of each _keys key."""
    k = keys.astype(np.int64).view(np.uint64)
    return ((k >> np.uint64(32)).astype(np.int64) - _OFFSET,
            (k & np.uint64(0xFFFFFFFF)).astype(np.int64) - _OFFSET)


#: the 8 neighbours of a cell, (di, dj): the k-th and the (k + 4)-th are opposite
_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (1, -1), (-1, 0), (0, -1), (-1, -1), (-1, 1))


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
    lowest-layer medians); a cell's low quantile of them is recomputed, for all cells asked at
    once, only when it got a new sample since it was last asked, and its ground (that quantile
    capped by its neighbours') when it or a neighbour did."""

    def __init__(self, config: GroundConfig | None = None) -> None:
        self.config = config or GroundConfig()
        self._row: dict[int, int] = {}  # cell key (_keys) -> row
        self._sorted_keys = np.zeros(0, np.int64)  # the same, as sorted arrays
        self._sorted_rows = np.zeros(0, np.int64)
        cap, m = 1024, self.config.max_samples
        self._buf = np.empty((cap, m))
        self._count = np.zeros(cap, np.int64)  # samples ever added per row
        self._low = np.full(cap, np.nan)
        self._dirty = np.zeros(cap, bool)  # the low quantile is out of date
        self._ground = np.full(cap, np.nan)
        self._stale = np.zeros(cap, bool)  # the ground is out of date
        self._keys = np.zeros(cap, np.int64)  # each row's cell key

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
            if n0 + len(new) > len(self._count):
                self._grow(n0 + len(new))
            self._keys[rows[new]] = keys[new]
            self._row.update(zip(keys[new].tolist(), rows[new].tolist(), strict=True))
            order = np.argsort(keys[new])
            at = np.searchsorted(sk, keys[new][order])
            self._sorted_keys = np.insert(sk, at, keys[new][order])
            self._sorted_rows = np.insert(self._sorted_rows, at, rows[new][order])
        return rows

    def _grow(self, need: int) -> None:
        cap = max(need, 2 * len(self._count))
        extra = cap - len(self._count)
        self._buf = np.concatenate([self._buf, np.empty((extra, self._buf.shape[1]))])
        self._count = np.concatenate([self._count, np.zeros(extra, np.int64)])
        self._low = np.concatenate([self._low, np.full(extra, np.nan)])
        self._dirty = np.concatenate([self._dirty, np.zeros(extra, bool)])
        self._ground = np.concatenate([self._ground, np.full(extra, np.nan)])
        self._stale = np.concatenate([self._stale, np.zeros(extra, bool)])
        self._keys = np.concatenate([self._keys, np.zeros(extra, np.int64)])

    def add_scan(self, xyz: np.ndarray, origin: np.ndarray | None = None) -> None:
        """Add one scan's points (N, 3), site ENU, with the LiDAR origin at each one's firing
        (N, 3; None: no slope cut). Only each cell's lowest layer is used, so stems, shrubs and
        logs above the ground barely move it."""
        c = self.config
        if origin is not None and len(xyz):
            reach = np.hypot(xyz[:, 0] - origin[:, 0], xyz[:, 1] - origin[:, 1])
            xyz = xyz[xyz[:, 2] - origin[:, 2] <= c.max_slope * reach]
        if len(xyz) == 0:
            return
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
        # each cell's lowest layer (its points within layer_m of its lowest) and its lower median
        zs = z[order]
        n_layer = np.add.reduceat(zs <= np.repeat(zs[starts], counts) + c.layer_m, starts)
        picks = order[starts[keep] + (n_layer[keep] - 1) // 2]
        rows = self._rows(key[order[starts[keep]]], create=True)  # unique: one sample per cell
        self._buf[rows, self._count[rows] % c.max_samples] = z[picks]
        self._count[rows] += 1
        self._dirty[rows] = True
        self._stale[rows] = True
        around = self._neighbour_rows(rows)
        self._stale[around[around >= 0]] = True

    def _neighbour_rows(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 8) the rows of each row's 8 neighbour cells (-1: no data)."""
        i, j = _cells_of(self._keys[rows])
        keys = np.concatenate([_keys(i + di, j + dj) for di, dj in _NEIGHBOURS])
        return self._rows(keys, False).reshape(len(_NEIGHBOURS), -1).T

    def _refresh_lows(self, rows: np.ndarray) -> None:
        """Recompute the low quantile (``sample_quantile``, the lower sample) of each cell's
        samples for the dirty rows among ``rows``."""
        dirty = np.unique(rows[self._dirty[rows]])
        if dirty.size:
            m = self.config.max_samples
            n = np.minimum(self._count[dirty], m)
            vals = np.where(np.arange(m)[None, :] < n[:, None], self._buf[dirty], np.inf)
            vals.sort(axis=1)
            at = ((n - 1) * self.config.sample_quantile).astype(np.int64)
            self._low[dirty] = vals[np.arange(len(dirty)), at]
            self._dirty[dirty] = False

    def _heights_of(self, rows: np.ndarray) -> np.ndarray:
        """Ground (m) of cell rows (-1: NaN): each cell's low quantile, cut to at most
        ``max_step_m`` above the lowest mean of the low quantiles of two opposite known neighbours
        (not cut where no opposite pair is known); recomputed where the cell or a neighbour
        changed."""
        ok = rows >= 0
        stale = np.unique(rows[ok][self._stale[rows[ok]]])
        if stale.size:
            c = self.config
            around = self._neighbour_rows(stale)
            self._refresh_lows(np.concatenate([stale, around[around >= 0]]))
            vals = np.where(around >= 0, self._low[around], np.inf)
            pairs = 0.5 * (vals[:, :4] + vals[:, 4:])  # inf where either is unknown
            cap = pairs.min(axis=1) + c.max_step_m
            self._ground[stale] = np.minimum(self._low[stale], cap)
            self._stale[stale] = False
        out = np.full(len(rows), np.nan)
        out[ok] = self._ground[rows[ok]]
        return out

    def _cell(self, cell: tuple[int, int]) -> float | None:
        """A cell's ground (``_heights_of``; None: no data)."""
        row = self._row.get(_key(*cell))
        if row is None:
            return None
        return float(self._heights_of(np.array([row]))[0])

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
