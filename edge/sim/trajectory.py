"""The vehicle's trajectory: a smooth loop along one lane of the plot, driven at 0.3-1.5 m/s.

The loop runs east along the lane 0.9 m south of its centreline, turns round in a balloon loop
outside the stocked area, and comes back 0.9 m north of it; the corners are rounded by Gaussian
smoothing so the curvature (the yaw rate) is continuous. The speed is a smooth random profile
with a start from rest and optional stops. The base frame (REP-103: x forward, y left, z up) sits
on the ground under the vehicle's centre; roll and pitch follow the terrain under four wheels.

Times are float64 seconds since the simulation start; positions site ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from edge.sim.scene import Scene

WHEELBASE_M = 2.4
TRACK_M = 1.8
LANE_OFFSET_M = 0.9
_PATH_STEP_M = 0.05
_SPEED_GRID_S = 0.01


@dataclass(frozen=True)
class SpeedProfile:
    """Knobs of the speed profile (m/s, s)."""

    v_min: float = 0.3
    v_max: float = 1.5
    v_mean: float = 0.9
    ramp_s: float = 3.0  # start from rest
    stop_every_s: float = 45.0  # mean interval between stops; 0 = no stops
    stop_s: tuple[float, float] = (2.0, 5.0)


@dataclass(frozen=True, eq=False)
class PoseSamples:
    """Vehicle poses at ``t_s`` (N,): base origin ``p`` (N, 3) site ENU m, ``R`` (N, 3, 3)
    R_site_base, ``speed`` (N,) m/s."""

    t_s: np.ndarray
    p: np.ndarray
    R: np.ndarray
    speed: np.ndarray


def _loop_waypoints(e_min: float, e_max: float, lane_n: float, wiggle_phase: float) -> np.ndarray:
    """Closed polyline (M, 2) of the loop before smoothing."""
    r = LANE_OFFSET_M
    e_out = np.arange(e_min - 2.0, e_max + 2.0, _PATH_STEP_M)
    wig = 0.25 * np.sin(2 * np.pi * e_out / 17.0 + wiggle_phase)
    out = np.column_stack([e_out, lane_n - r + wig])
    back = np.column_stack([e_out[::-1], lane_n + r + wig[::-1]])

    def balloon(e_end: float, sign: float) -> np.ndarray:
        # a balloon loop (counter-clockwise, radius 3.5 m) beyond the end of the lane: from the
        # arriving side of the lane to the leaving side
        c = np.array([e_end + sign * 5.0, lane_n])
        a0 = np.arctan2(-sign * r, -sign * 5.0)
        ang = a0 + np.linspace(0, 2 * np.pi - 2 * abs(np.arctan2(r, 5.0)), 120)
        return c + 3.5 * np.column_stack([np.cos(ang), np.sin(ang)])

    east = balloon(e_max + 2.0, +1.0)
    west = balloon(e_min - 2.0, -1.0)
    return np.vstack([out, east, back, west])


def _resample_closed(pts: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    closed = np.vstack([pts, pts[:1]])
    q = np.arange(0.0, total, step)
    return np.column_stack([np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])])


class Trajectory:
    """Pose of the vehicle at any time of a run of ``duration_s`` seconds along ``lane``."""

    def __init__(
        self,
        scene: Scene,
        lane: int,
        duration_s: float,
        rng: np.random.Generator,
        speed: SpeedProfile | None = None,
    ) -> None:
        if not 0 <= lane < len(scene.lanes_north_m):
            raise ValueError(
                f"lane {lane} does not exist: this plot has lanes 0..{len(scene.lanes_north_m) - 1}"
            )
        self.scene = scene
        self.lane = lane
        self.duration_s = float(duration_s)
        self.speed_profile = speed or SpeedProfile()
        e_min, e_max = scene.bounds[0], scene.bounds[1]
        raw = _loop_waypoints(e_min, e_max, scene.lanes_north_m[lane], rng.uniform(0, 2 * np.pi))
        pts = _resample_closed(raw, _PATH_STEP_M)
        sigma = 1.5 / _PATH_STEP_M
        pts = np.column_stack(
            [gaussian_filter1d(pts[:, i], sigma, mode="wrap") for i in range(2)]
        )
        # (no second resampling: linear interpolation would put kinks into the curvature)
        seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        self.loop_length_m = float(s[-1])
        self._path = CubicSpline(s, np.vstack([pts, pts[:1]]), bc_type="periodic")
        self._build_speed(rng)

    # ------------------------------------------------------------------ speed and arclength
    def _build_speed(self, rng: np.random.Generator) -> None:
        sp = self.speed_profile
        n = int(np.ceil(self.duration_s / _SPEED_GRID_S)) + 3
        t = np.arange(n) * _SPEED_GRID_S
        amp = (sp.v_max - sp.v_min) / 2
        v = np.full(n, sp.v_mean)
        for period, a in ((23.0, 0.45), (9.0, 0.25), (4.1, 0.1)):
            v += a * amp * np.sin(2 * np.pi * t / (period * rng.uniform(0.8, 1.25))
                                  + rng.uniform(0, 2 * np.pi))
        v = np.clip(v, sp.v_min, sp.v_max)
        ramp = np.clip(t / max(sp.ramp_s, 1e-9), 0.0, 1.0)
        v *= 0.5 - 0.5 * np.cos(np.pi * ramp)
        if sp.stop_every_s > 0:
            t_stop = sp.ramp_s + rng.exponential(sp.stop_every_s)
            while t_stop < self.duration_s:
                hold = rng.uniform(*sp.stop_s)
                taper = 1.5
                x = np.abs(t - t_stop) - hold / 2
                w = np.where(
                    x <= 0, 1.0, np.where(x < taper, 0.5 + 0.5 * np.cos(np.pi * x / taper), 0.0)
                )
                v *= 1.0 - w
                t_stop += hold + 2 * taper + rng.exponential(sp.stop_every_s)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * _SPEED_GRID_S)])
        self._s_of_t = CubicHermiteSpline(t, s, v)
        self._v_of_t = CubicHermiteSpline(t, v, np.gradient(v, _SPEED_GRID_S))
        self._t_max = float(t[-1])

    def arclength(self, t_s: np.ndarray) -> np.ndarray:
        """Distance driven (m) by time t_s."""
        return self._s_of_t(np.clip(t_s, 0.0, self._t_max))

    def speed(self, t_s: np.ndarray) -> np.ndarray:
        """Ground speed (m/s) at t_s."""
        return np.clip(self._v_of_t(np.clip(t_s, 0.0, self._t_max)), 0.0, None)

    # ------------------------------------------------------------------ geometry
    def path_xy(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 2) east, north of the base origin at t_s."""
        s = self.arclength(np.asarray(t_s, dtype=np.float64)) % self.loop_length_m
        return self._path(s)

    def sample(self, t_s: np.ndarray) -> PoseSamples:
        """Exact poses at times t_s (s), vectorised."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        s = self.arclength(t) % self.loop_length_m
        xy = self._path(s)
        tan = self._path(s, 1)
        f = tan / np.linalg.norm(tan, axis=1, keepdims=True)
        left = np.column_stack([-f[:, 1], f[:, 0]])
        terrain = self.scene.terrain
        half_b, half_t = WHEELBASE_M / 2, TRACK_M / 2
        wheels = np.stack(
            [xy + sb * half_b * f + st * half_t * left for sb in (1, -1) for st in (1, -1)]
        )  # (4, N, 2): front-left, front-right, rear-left, rear-right
        hz = terrain.height(wheels[..., 0], wheels[..., 1])
        z = hz.mean(axis=0)
        pitch = -np.arctan2(0.5 * (hz[0] + hz[1] - hz[2] - hz[3]), WHEELBASE_M)
        roll = np.arctan2(0.5 * (hz[0] + hz[2] - hz[1] - hz[3]), TRACK_M)
        yaw = np.arctan2(f[:, 1], f[:, 0])
        R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        p = np.column_stack([xy, z])
        return PoseSamples(t_s=t, p=p, R=R, speed=self.speed(t))

    def point_track(self, t_s: np.ndarray, xyz_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (N, 3) and R_site_base (N, 3, 3) of a point fixed at ``xyz_base`` (m,
        base frame) at times t_s."""
        ps = self.sample(t_s)
        return ps.p + ps.R @ np.asarray(xyz_base, dtype=np.float64), ps.R

    def kinematics(
        self, t_s: np.ndarray, xyz_base: np.ndarray, R_base_sensor: np.ndarray, dt: float = 0.005
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For a sensor rigidly mounted at ``xyz_base`` with rotation ``R_base_sensor``:
        R_site_sensor (N, 3, 3), velocity (N, 3) site m/s, specific force (N, 3) in the sensor
        frame m/s^2 (gravity 9.80665 m/s^2 included, as an accelerometer reads it) and angular
        rate (N, 3) in the sensor frame rad/s. By central differences over ``dt`` seconds."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        tt = np.concatenate([t - dt, t, t + dt])
        p, R = self.point_track(tt, xyz_base)
        n = t.size
        p0, p1, p2 = p[:n], p[n : 2 * n], p[2 * n :]
        Rs = R @ R_base_sensor
        R0, R1, R2 = Rs[:n], Rs[n : 2 * n], Rs[2 * n :]
        vel = (p2 - p0) / (2 * dt)
        acc = (p2 - 2 * p1 + p0) / dt**2
        acc[:, 2] += 9.80665
        f_sensor = np.einsum("nji,nj->ni", R1, acc)
        rel = Rotation.from_matrix(np.einsum("nji,njk->nik", R0, R2))
        omega = rel.as_rotvec() / (2 * dt)
        return R1, vel, f_sensor, omega


class PoseTable:
    """Poses sampled every ``step_s`` over [t0, t1], linearly interpolated at any time inside:
    the cheap way to give every laser firing its own pose (the vehicle moves < 1 mm per ms)."""

    def __init__(self, traj: Trajectory, t0: float, t1: float, step_s: float = 0.002) -> None:
        n = int(np.ceil((t1 - t0) / step_s)) + 2
        self.t0 = t0
        self.step = step_s
        ps = traj.sample(t0 + np.arange(n) * step_s)
        self._p = ps.p
        self._R = ps.R.reshape(n, 9)

    def columns(self, t_col_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
        """Per column start time t_col_s (C,): base origin (C, 3), R_site_base (C, 9,
        row-major) and their rates of change (per second) there: linear in time between the
        table's samples like ``at``, so ``p + dt * dp`` is the pose dt seconds later (for dt
        shorter than the table step) without materialising every firing's pose."""
        x = (np.asarray(t_col_s) - self.t0) / self.step
        i = np.clip(np.floor(x).astype(np.int64), 0, len(self._p) - 2)
        w = (x - i)[:, None]
        dp = self._p[i + 1] - self._p[i]
        dR = self._R[i + 1] - self._R[i]
        p_c = self._p[i] + w * dp
        R_c = self._R[i] + w * dR
        inv = 1.0 / self.step
        return p_c, R_c, dp * inv, dR * inv

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) base origin and (N, 3, 3) R_site_base at t_s (within the table's span)."""
        x = (np.asarray(t_s) - self.t0) / self.step
        i = np.clip(np.floor(x).astype(np.int64), 0, len(self._p) - 2)
        w = (x - i)[:, None]
        p = self._p[i] * (1 - w) + self._p[i + 1] * w
        R = self._R[i] * (1 - w) + self._R[i + 1] * w
        return p, R.reshape(-1, 3, 3)
