"""A grid hash of the tree map's track ids by horizontal position."""

from __future__ import annotations

import math


class TrackGrid:
    """A grid hash of track ids by horizontal position (cells of ``cell_m`` metres)."""

    def __init__(self, cell_m: float) -> None:
        self.cell_m = cell_m
        self._cells: dict[tuple[int, int], list[int]] = {}
        self._where: dict[int, tuple[int, int]] = {}

    def cell(self, east_m: float, north_m: float) -> tuple[int, int]:
        return (math.floor(east_m / self.cell_m), math.floor(north_m / self.cell_m))

    def put(self, track_id: int, east_m: float, north_m: float) -> None:
        key = self.cell(east_m, north_m)
        old = self._where.get(track_id)
        if old == key:
            return
        if old is not None:
            self._cells[old].remove(track_id)
            if not self._cells[old]:
                del self._cells[old]
        self._cells.setdefault(key, []).append(track_id)
        self._where[track_id] = key

    def remove(self, track_id: int) -> None:
        key = self._where.pop(track_id, None)
        if key is not None:
            self._cells[key].remove(track_id)
            if not self._cells[key]:
                del self._cells[key]

    def near(self, east_m: float, north_m: float) -> list[int]:
        """Ids in the 3 x 3 cells around a point (every track within one cell size), sorted."""
        return self._around(east_m, north_m, 1)

    def within(self, east_m: float, north_m: float, radius_m: float) -> list[int]:
        """Ids in the cells that reach within ``radius_m`` of a point (a square of cells: a
        superset of the tracks within it), sorted."""
        return self._around(east_m, north_m, math.ceil(radius_m / self.cell_m))

    def _around(self, east_m: float, north_m: float, k: int) -> list[int]:
        """Ids in the (2k + 1) x (2k + 1) cells centred on a point's cell, sorted."""
        cx, cy = self.cell(east_m, north_m)
        found: list[int] = []
        for dx in range(-k, k + 1):
            for dy in range(-k, k + 1):
                found.extend(self._cells.get((cx + dx, cy + dy), ()))
        return sorted(found)
