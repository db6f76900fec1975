"""edge.pose.quaternion against scipy's Rotation/Slerp (what PoseTrack used before)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from edge.pose.quaternion import quat_to_matrix, rot_z, slerp, yaw_zyx

RNG = np.random.default_rng(3)


def _samples(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """(t int64 ns, quaternions w x y z) of a wandering attitude, every third one negated (the
    same rotation: the shorter arc must still be taken)."""
    t = np.cumsum(RNG.integers(2_000_000, 12_000_000, n)).astype(np.int64)
    r = Rotation.from_rotvec(np.cumsum(RNG.normal(0, 0.08, (n, 3)), axis=0))
    q = r.as_quat()[:, [3, 0, 1, 2]]
    q[::3] *= -1
    return t, q


def test_slerp_is_scipys_inside_and_held_past_the_ends() -> None:
    t, q = _samples()
    tq = RNG.integers(t[0] - 50_000_000, t[-1] + 50_000_000, 2000)
    tq[:3] = t[:3]  # at the samples themselves
    ref = Slerp((t - t[0]).astype(float), Rotation.from_quat(q[:, [1, 2, 3, 0]]))(
        (np.clip(tq, t[0], t[-1]) - t[0]).astype(float)).as_matrix()
    got = quat_to_matrix(slerp(t, q, tq))
    assert np.abs(got - ref).max() < 1e-12
    held = quat_to_matrix(slerp(t, q, np.array([t[0] - 10**9, t[-1] + 10**9])))
    assert np.allclose(held, quat_to_matrix(q[[0, -1]]), atol=1e-15)


def test_one_sample_is_held_everywhere() -> None:
    q = np.array([[0.0, 0.0, 0.0, 2.0]])  # not normalised: normalised on the way
    got = slerp(np.array([5]), q, np.array([0, 5, 10**12]))
    assert np.allclose(got, [[0, 0, 0, 1]] * 3)


def test_yaw_and_rot_z_invert_scipys_zyx() -> None:
    angles = RNG.uniform([-np.pi, -1.2, -np.pi], [np.pi, 1.2, np.pi], (500, 3))
    R = Rotation.from_euler("ZYX", angles).as_matrix()
    assert np.allclose(yaw_zyx(R), angles[:, 0], atol=1e-12)
    # replacing the yaw keeps pitch and roll: Rz(new - old) R = Rz(new) Ry Rx
    new = RNG.uniform(-np.pi, np.pi, 500)
    swapped = rot_z(new - angles[:, 0]) @ R
    ref = Rotation.from_euler("ZYX", np.column_stack([new, angles[:, 1:]])).as_matrix()
    assert np.abs(swapped - ref).max() < 1e-12
