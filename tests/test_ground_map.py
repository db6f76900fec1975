"""The ground map under stems, shrubs and crowns: cells whose every scan sees only a stem or its
foliage take their ground from the cells around them, and steep plane terrain is followed."""

from __future__ import annotations

import numpy as np
import pytest

from edge.perception.ground import GroundConfig, GroundMap

SENSOR = np.array([0.0, 0.0, 1.05])


def terrain(e: np.ndarray, n: np.ndarray) -> np.ndarray:
    return 0.08 * e - 0.05 * n


def _ground_points(rng: np.random.Generator, n: int, hole: tuple[float, float, float]):
    """Ground returns on a 16 x 16 m patch, none within the hole (east, north, radius m)."""
    xy = rng.uniform(-8, 8, (n, 2)) + np.array([8.0, 0.0])
    e, nn, r = hole
    xy = xy[np.hypot(xy[:, 0] - e, xy[:, 1] - nn) > r]
    return np.column_stack([xy, terrain(*xy.T) + rng.normal(0, 0.01, len(xy))])


def _stem(rng: np.random.Generator, centre, radius: float, low: float, high: float, n: int):
    """Points on the sensor-facing half of a vertical cylinder, from low to high m above the
    terrain at its centre."""
    facing = np.arctan2(SENSOR[1] - centre[1], SENSOR[0] - centre[0])
    a = facing + rng.uniform(-np.pi / 2, np.pi / 2, n)
    xy = np.asarray(centre) + radius * np.column_stack([np.cos(a), np.sin(a)])
    z = terrain(*np.asarray(centre, float)) + rng.uniform(low, high, n)
    return np.column_stack([xy, z])


def test_a_cell_that_only_a_stem_fills_takes_the_ground_around_it() -> None:
    """A 50 cm stem fills its cell, with no ground return in it (a stem shadows its own footing
    from a LiDAR beside it; its lowest 0.3 m hidden by litter), and crown foliage fills the cell
    behind it: their ground is the terrain to within max_step_m, not the stem's lowest layer
    nor the crown (a fixed quantile of the stem cell's heights is about 1 m up)."""
    rng = np.random.default_rng(3)
    gm = GroundMap()
    for _ in range(8):  # scans
        pts = np.concatenate([
            _ground_points(rng, 6000, (7.6, 0.5, 1.1)),
            _stem(rng, (7.5, 0.5), 0.25, 0.3, 8.0, 1500),
            _stem(rng, (8.5, 0.5), 0.3, 9.0, 12.0, 300),
        ])
        gm.add_scan(pts, np.broadcast_to(SENSOR, pts.shape))
    q = np.array([[7.5, 0.5], [8.5, 0.5], [7.0, 0.2]])
    err = gm.heights(q[:, 0], q[:, 1]) - terrain(*q.T)
    assert np.all(err > -0.03) and np.all(err < GroundConfig().max_step_m + 0.02), err
    assert gm.height(3.0, -2.0) == pytest.approx(float(terrain(3.0, -2.0)), abs=0.03)


def test_points_too_high_above_the_lidar_are_not_ground() -> None:
    """A 3 x 3 cell patch whose only returns are crown foliage 10 m up (no cell around the
    middle one sees the ground either, so no neighbour caps it) has no ground sample with the
    slope cut: the query falls back to the cells around the patch."""
    rng = np.random.default_rng(4)
    crown = np.column_stack([rng.uniform(4.0, 7.0, 900), rng.uniform(-1.0, 2.0, 900),
                             rng.uniform(10.0, 11.0, 900)])
    ground = _ground_points(rng, 8000, (5.5, 0.5, 2.3))
    pts = np.concatenate([ground, crown])
    cut, uncut = GroundMap(), GroundMap()
    cut.add_scan(pts, np.broadcast_to(SENSOR, pts.shape))
    uncut.add_scan(pts)
    assert uncut.height(5.5, 0.5) > 9.0
    assert cut.height(5.5, 0.5) == pytest.approx(float(terrain(5.5, 0.5)), abs=0.1)


@pytest.mark.parametrize("slope", [0.0, 0.4])
def test_the_cap_leaves_plane_terrain_alone(slope: float) -> None:
    """On a plane, however steep, every cell's ground is its own (each opposite pair's mean is
    the cell's value): the capped map equals the uncapped one and follows the plane."""
    rng = np.random.default_rng(5)
    capped, uncapped = GroundMap(), GroundMap(GroundConfig(max_step_m=np.inf))
    for _ in range(4):
        xy = rng.uniform(-10, 10, (20000, 2))
        pts = np.column_stack([xy, slope * xy[:, 0] + rng.normal(0, 0.01, len(xy))])
        capped.add_scan(pts)
        uncapped.add_scan(pts)
    q = rng.uniform(-8, 8, (300, 2))
    got = capped.heights(q[:, 0], q[:, 1])
    assert np.array_equal(got, uncapped.heights(q[:, 0], q[:, 1]))
    # a cell's lowest layer is its downhill strip: on a slope the ground is biased low by up to
    # the slope's rise over half a cell (as the low quantile it replaced was)
    err = got - slope * q[:, 0]
    assert np.all(err > -(slope * GroundConfig().cell_m / 2 + 0.03)) and np.all(err < 0.03)
