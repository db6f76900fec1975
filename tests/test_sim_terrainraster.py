"""The LiDAR's tabulated terrain and per-column poses agree with the exact models they replace."""

from __future__ import annotations

import numpy as np

from edge.sim.scene import make_scene
from edge.sim.seeding import generator
from edge.sim.terrainraster import TerrainRaster, terrain_raster
from edge.sim.trajectory import PoseTable, SpeedProfile, Trajectory


def test_raster_height_and_gradient_match_the_analytic_terrain() -> None:
    sc = make_scene(4)
    ter = sc.terrain
    grid = TerrainRaster(ter, sc.bounds, pad_m=40.0)
    rng = np.random.default_rng(1)
    e0, e1, n0, n1 = sc.bounds
    e = rng.uniform(e0 - 30.0, e1 + 30.0, 20000)
    n = rng.uniform(n0 - 30.0, n1 + 30.0, 20000)
    h, ge, gn = grid.height_and_gradient(e, n)
    h_ref, ge_ref, gn_ref = ter.height_and_gradient(e, n)
    slope = float(np.hypot(ge_ref, gn_ref).max())
    # bilinear weights quantised to 1/32 cell: at most slope x res / 64 off, plus a little
    assert np.abs(h - h_ref).max() < slope * grid.res / 64 + 1e-3
    assert np.abs(ge - ge_ref).max() < 0.02 and np.abs(gn - gn_ref).max() < 0.02
    assert np.array_equal(grid.height(e, n), h)
    pts = grid.height(e.reshape(100, 200), n.reshape(100, 200))
    assert pts.shape == (100, 200) and np.array_equal(pts.reshape(-1), h)
    assert terrain_raster(ter, tuple(sc.bounds)) is terrain_raster(ter, tuple(sc.bounds))


def test_pose_columns_extrapolate_to_the_poses_of_later_firings() -> None:
    sc = make_scene(4)
    traj = Trajectory(sc, 0, 20.0, generator(4, "trajectory", 0), SpeedProfile())
    table = PoseTable(traj, 3.0, 4.0)
    t_col = np.linspace(3.0, 3.99, 500)
    p, R, dp, dR = table.columns(t_col)
    for dt in (0.0, 2e-5, 3.5e-5):
        p_ref, R_ref = table.at(t_col + dt)
        assert np.allclose(p + dt * dp, p_ref, atol=1e-9)
        assert np.allclose((R + dt * dR).reshape(-1, 3, 3), R_ref, atol=1e-9)
    exact = traj.sample(t_col)
    assert np.abs(p - exact.p).max() < 1e-3             # the table itself: < 1 mm
