"""The Kalman filter of a tree's track: a static state observed directly (F = H = I).

x: the state (east m, north m, dbh cm) or any other vector of n, (n,) or a (n, 1) column; p: its
(n, n) covariance, in the same units squared. The update takes the Joseph form,
(I - K) P (I - K)^T + K R K^T, which stays positive semi-definite for any gain. These are the
general filter's steps with every product by F = H = I dropped (exact in floating point): the
same results as filterpy's predict and update with F = H = I, bit for bit, without its imports
(scipy.stats, matplotlib).
"""

from __future__ import annotations

import numpy as np


def predict(x: np.ndarray, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prior (x, P + Q) of a state that does not move, with process noise Q (n, n)."""
    return x, p + q


def update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """The posterior (x, P) after the direct observation z (n values, taken in x's shape) of the
    state with noise R (n, n): gain K = P (P + R)^-1, x + K (z - x), and P in the Joseph form."""
    k = np.dot(p, np.linalg.inv(p + r))
    i_k = np.eye(len(x)) - k
    innovation = np.reshape(z, np.shape(x)) - x
    return x + np.dot(k, innovation), np.dot(np.dot(i_k, p), i_k.T) + np.dot(np.dot(k, r), k.T)
