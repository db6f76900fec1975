"""Vectorised unit-quaternion and rotation-matrix helpers for the pose track's hot path.

Quaternions are (w, x, y, z), Hamilton convention, as the Xsens IMU gives them; matrices map
body-frame vectors into the reference frame. scipy's ``Rotation``/``Slerp`` compute the same
things but build objects per call, which cost more than the arithmetic at the ~100 query times
of one LiDAR rotation (PoseTrack.at runs once per rotation).
"""

from __future__ import annotations

import numpy as np

#: the products (index pairs into w, x, y, z) whose sums (first + sign * second) make each
#: matrix entry, row-major: 1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy), ...
_FIRST = (np.array([2, 1, 1, 1, 1, 2, 1, 2, 1]), np.array([2, 2, 3, 2, 1, 3, 3, 3, 1]))
_SECOND = (np.array([3, 0, 0, 0, 3, 0, 0, 0, 2]), np.array([3, 3, 2, 3, 3, 1, 2, 1, 2]))
_SIGN = np.array([1.0, -1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0])
_DIAGONAL = np.array([0, 4, 8])


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (normalised here) -> (N, 3, 3) rotation matrices: the textbook
    entries (1 - 2 (y^2 + z^2), 2 (xy - wz), ...), from all the pairwise products at once."""
    q = np.asarray(q_wxyz, float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    products = q[:, :, None] * q[:, None, :]  # (N, 4, 4); x * y == y * x exactly
    # a - b is a + (-b) exactly, and 1 - 2 s is 1 - (2 s): the entries' bits are the textbook's
    m = 2.0 * (products[:, _FIRST[0], _FIRST[1]] + _SIGN * products[:, _SECOND[0], _SECOND[1]])
    m[:, _DIAGONAL] = 1.0 - m[:, _DIAGONAL]
    return m.reshape(-1, 3, 3)


def slerp(t_samples: np.ndarray, q_samples: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of the (M, 4) unit quaternions stamped ``t_samples`` (M,)
    (int64 ns, increasing) at ``t_query`` (N,) along the shorter arc; held past either end.
    Returns (N, 4) unit quaternions."""
    ts = np.asarray(t_samples, np.int64)
    q = np.asarray(q_samples, float)
    tq = np.minimum(np.maximum(np.asarray(t_query, np.int64), ts[0]), ts[-1])
    if len(ts) == 1:
        return np.repeat(q[:1] / np.linalg.norm(q[0]), len(tq), axis=0)
    i = np.minimum(np.maximum(np.searchsorted(ts, tq, side="right") - 1, 0), len(ts) - 2)
    span = (ts[i + 1] - ts[i]).astype(float)
    f = np.where(span > 0, (tq - ts[i]).astype(float) / np.where(span > 0, span, 1.0), 0.0)
    q0, q1 = q[i], q[i + 1]
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6  # nearly equal: linear interpolation is exact to rounding
    s = np.sin(np.where(small, 1.0, theta))
    a = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / s)
    b = np.where(small, f, np.sin(f * theta) / s)
    out = a[:, None] * q0 + b[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def yaw_zyx(R: np.ndarray) -> np.ndarray:
    """(N,) yaw (rad) of (N, 3, 3) matrices decomposed as Rz(yaw) Ry(pitch) Rx(roll)."""
    return np.arctan2(R[:, 1, 0], R[:, 0, 0])


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about z by ``angle_rad`` (N,)."""
    a = np.asarray(angle_rad, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0] = c
    R[:, 0, 1] = -s
    R[:, 1, 0] = s
    R[:, 1, 1] = c
    R[:, 2, 2] = 1.0
    return R
