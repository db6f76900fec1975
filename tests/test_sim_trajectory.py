"""The vehicle trajectory: speeds, smoothness, attitude on the terrain, lanes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge.sim.scene import make_scene
from edge.sim.seeding import generator
from edge.sim.trajectory import SpeedProfile, Trajectory


@pytest.fixture(scope="module")
def traj():
    return Trajectory(make_scene(2), 0, 300.0, generator(2, "trajectory", 0))


def test_speed_stays_in_the_vehicle_range_and_it_stops(traj):
    t = np.arange(0.0, 300.0, 0.05)
    v = traj.speed(t)
    moving = t > traj.speed_profile.ramp_s
    assert v.max() <= 1.5 + 1e-9
    assert np.all(v >= 0)
    assert (v[moving] < 0.05).sum() > 20  # it stops now and then (stops on by default)
    cruising = v[moving & (v > 0.29)]
    assert cruising.min() >= 0.29 and np.median(cruising) > 0.5
    ps = traj.sample(t)
    step = np.linalg.norm(np.diff(ps.p[:, :2], axis=0), axis=1) / 0.05
    np.testing.assert_allclose(step, 0.5 * (v[1:] + v[:-1]), atol=0.03)


def test_no_stops_when_switched_off():
    tr = Trajectory(make_scene(2), 1, 120.0, generator(2, "trajectory", 1),
                    SpeedProfile(stop_every_s=0.0))
    v = tr.speed(np.arange(5.0, 120.0, 0.1))
    assert v.min() >= 0.3 - 1e-9


def test_path_is_smooth_and_stays_in_the_lane_corridor(traj):
    t = np.arange(0.0, 300.0, 0.02)
    ps = traj.sample(t)
    yaw = np.unwrap(Rotation.from_matrix(ps.R).as_euler("ZYX")[:, 0])
    rate = np.diff(yaw) / 0.02
    assert np.abs(np.diff(rate)).max() < 0.02  # yaw rate continuous: no kinks
    scene = traj.scene
    inside = (ps.p[:, 0] > scene.bounds[0]) & (ps.p[:, 0] < scene.bounds[1])
    lane = scene.lanes_north_m[0]
    assert np.abs(ps.p[inside, 1] - lane).max() < scene.corridor_half_width_m - 0.9


def test_attitude_follows_the_terrain(traj):
    t = np.arange(10.0, 200.0, 0.5)
    ps = traj.sample(t)
    z_axis = ps.R[:, :, 2]
    normal = traj.scene.terrain.normal(ps.p[:, 0], ps.p[:, 1])
    tilt_err = np.degrees(np.arccos(np.clip(np.sum(z_axis * normal, axis=1), -1, 1)))
    assert np.median(tilt_err) < 2.0  # base z along the (wheel-averaged) ground normal
    tilt = np.degrees(np.arccos(z_axis[:, 2]))
    assert tilt.max() > 0.5  # it does roll and pitch on this terrain
    np.testing.assert_allclose(ps.p[:, 2], traj.scene.terrain.height(ps.p[:, 0], ps.p[:, 1]),
                               atol=0.15)


def test_kinematics_match_the_pose(traj):
    t = np.arange(20.0, 40.0, 0.01)
    R, vel, f, w = traj.kinematics(t, np.array([0.0, 0.0, 0.5]), np.eye(3))
    yaw = np.unwrap(Rotation.from_matrix(R).as_euler("ZYX")[:, 0])
    np.testing.assert_allclose(np.gradient(yaw, 0.01)[5:-5], (R @ w[..., None])[5:-5, 2, 0],
                               atol=2e-3)
    assert np.linalg.norm(f, axis=1).mean() == pytest.approx(9.80665, abs=0.05)
    assert np.linalg.norm(vel[:, :2], axis=1).max() < 1.6


def test_a_lane_that_does_not_exist_is_an_error():
    with pytest.raises(ValueError, match="lane 7"):
        Trajectory(make_scene(2), 7, 10.0, generator(2, "trajectory", 7))
