"""A ground height map of the site built from LiDAR scans as the vehicle drives.

A VLP-16 at about 1 m sees no ground within about 4 m of itself, so the ground under a stem
beside the path comes from earlier scans: each scan adds, per grid cell, a low quantile of the
heights of its points in that cell; a cell's ground is the median of what the scans gave it.
Frame: site ENU metres.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field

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
    """One int64 key per (i, j) cell, for fast 1-D grouping."""
    return (i + _OFFSET) * (1 << 32) + (j + _OFFSET)


@dataclass
class GroundMap:
    config: GroundConfig = field(default_factory=GroundConfig)
    _samples: dict[tuple[int, int], list[float]] = field(default_factory=dict)
    _height: dict[tuple[int, int], float] = field(default_factory=dict)
    _dirty: set[tuple[int, int]] = field(default_factory=set)

    def add_scan(self, xyz: np.ndarray) -> None:
        """Add one scan's points (N, 3), site ENU. Only their low quantile per cell is used, so
        stems, shrubs and logs above the ground barely move it."""
        if len(xyz) == 0:
            return
        c = self.config
        ij = np.floor(xyz[:, :2] / c.cell_m).astype(np.int64)
        key = _keys(ij[:, 0], ij[:, 1])
        order = np.lexsort((xyz[:, 2], key))
        key, z, ij = key[order], xyz[order, 2], ij[order]
        starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
        counts = np.diff(np.append(starts, len(z)))
        keep = counts >= c.min_points
        picks = starts[keep] + (counts[keep] * c.quantile).astype(np.int64)
        for cell, value in zip(
            map(tuple, ij[starts[keep]].tolist()), z[picks].tolist(), strict=True
        ):
            samples = self._samples.setdefault(cell, [])
            samples.append(value)
            del samples[: -c.max_samples]
            self._dirty.add(cell)

    def _cell(self, cell: tuple[int, int]) -> float | None:
        """A cell's ground: the median of its scans' low quantiles (computed when asked)."""
        if cell in self._dirty:
            self._dirty.discard(cell)
            self._height[cell] = statistics.median(self._samples[cell])
        return self._height.get(cell)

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

    def heights(self, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        """Ground under many points (m), bilinear between cell centres so it is continuous
        across cell borders; NaN where no ground is known. Lookups are per cell, not per point."""
        c = self.config
        u = np.asarray(east, float) / c.cell_m - 0.5
        v = np.asarray(north, float) / c.cell_m - 0.5
        i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        fu, fv = u - i0, v - j0
        _, first, inverse = np.unique(_keys(i0, j0), return_index=True, return_inverse=True)
        cells = list(zip(i0[first].tolist(), j0[first].tolist(), strict=True))
        total = np.zeros(len(u))
        weight = np.zeros(len(u))
        corners = ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                   (0, 1, (1 - fu) * fv), (1, 1, fu * fv))  # fmt: skip
        for di, dj, w in corners:
            values = np.array(
                [h if (h := self._cell((i + di, j + dj))) is not None else np.nan for i, j in cells]
            )[inverse]
            known = ~np.isnan(values)
            total[known] += w[known] * values[known]
            weight[known] += w[known]
        out = np.full(len(u), np.nan)
        good = weight > 1e-6
        out[good] = total[good] / weight[good]
        missing = np.flatnonzero(~good)
        if len(missing):  # no neighbouring cell: fall back to the wider search
            _, first_m, inv_m = np.unique(
                _keys(i0[missing], j0[missing]), return_index=True, return_inverse=True
            )
            wide = np.array(
                [
                    np.nan
                    if (h := self.height((i + 1) * c.cell_m, (j + 1) * c.cell_m)) is None
                    else h
                    for i, j in zip(
                        i0[missing][first_m].tolist(), j0[missing][first_m].tolist(), strict=True
                    )
                ]
            )
            out[missing] = wide[inv_m]
        return out
