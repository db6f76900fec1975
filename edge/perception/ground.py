"""A ground height map of the site built from LiDAR scans as the vehicle drives.

A VLP-16 at about 1 m sees no ground within about 4 m of itself, so the ground under a stem
beside the path comes from earlier scans: each scan adds, per grid cell, a low quantile of the
heights of its points in that cell; a cell's ground is the median of what the scans gave it.
Frame: site ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class GroundConfig:
    cell_m: float = 1.0
    quantile: float = 0.1  # of the heights of a scan's points in one cell
    min_points: int = 5  # per cell and scan
    max_samples: int = 32  # per cell: the most recent scans kept
    search_cells: int = 2  # how far a query looks for a cell with data


@dataclass
class GroundMap:
    config: GroundConfig = field(default_factory=GroundConfig)
    _samples: dict[tuple[int, int], list[float]] = field(default_factory=dict)
    _height: dict[tuple[int, int], float] = field(default_factory=dict)

    def add_scan(self, xyz: np.ndarray) -> None:
        """Add one scan's points (N, 3), site ENU. Only their low quantile per cell is used, so
        stems, shrubs and logs above the ground barely move it."""
        if len(xyz) == 0:
            return
        c = self.config
        ij = np.floor(xyz[:, :2] / c.cell_m).astype(np.int64)
        order = np.lexsort((xyz[:, 2], ij[:, 1], ij[:, 0]))
        ij, z = ij[order], xyz[order, 2]
        new = np.ones(len(z), bool)
        new[1:] = np.any(ij[1:] != ij[:-1], axis=1)
        starts = np.flatnonzero(new)
        counts = np.diff(np.append(starts, len(z)))
        keep = counts >= c.min_points
        picks = starts[keep] + (counts[keep] * c.quantile).astype(np.int64)
        for (i, j), value in zip(ij[starts[keep]].tolist(), z[picks].tolist(), strict=True):
            samples = self._samples.setdefault((i, j), [])
            samples.append(value)
            del samples[: -c.max_samples]
            self._height[(i, j)] = float(np.median(samples))

    def height(self, east: float, north: float) -> float | None:
        """Ground height (m) at a point: the nearest cells with data, weighted by distance;
        None when no scan has covered the neighbourhood."""
        c = self.config
        ci, cj = int(np.floor(east / c.cell_m)), int(np.floor(north / c.cell_m))
        for radius in range(c.search_cells + 1):
            found = []
            for i in range(ci - radius, ci + radius + 1):
                for j in range(cj - radius, cj + radius + 1):
                    h = self._height.get((i, j))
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
        corners = np.stack([i0, j0], axis=1)
        cells, inverse = np.unique(corners, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        total = np.zeros(len(u))
        weight = np.zeros(len(u))
        for di, dj, w in (
            (0, 0, (1 - fu) * (1 - fv)),
            (1, 0, fu * (1 - fv)),
            (0, 1, (1 - fu) * fv),
            (1, 1, fu * fv),
        ):
            values = np.array(
                [self._height.get((i + di, j + dj), np.nan) for i, j in cells.tolist()]
            )[inverse]
            known = ~np.isnan(values)
            total[known] += w[known] * values[known]
            weight[known] += w[known]
        out = np.full(len(u), np.nan)
        good = weight > 1e-6
        out[good] = total[good] / weight[good]
        missing = np.flatnonzero(~good)
        if len(missing):  # no neighbouring cell: fall back to the wider search
            cells_m, inv_m = np.unique(corners[missing], axis=0, return_inverse=True)
            wide = np.array(
                [
                    np.nan
                    if (h := self.height((i + 1) * c.cell_m, (j + 1) * c.cell_m)) is None
                    else h
                    for i, j in cells_m.tolist()
                ]
            )
            out[missing] = wide[inv_m.ravel()]
        return out
