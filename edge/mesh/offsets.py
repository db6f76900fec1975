"""The joint position solution: tree positions and per-unit GNSS offsets from shared trees.

Model (site ENU metres). Unit u's estimate of tree k is z_i = s_k + o_u + n_i, where
n_i ~ N(0, C_i - B_u) is independent between trees and units, o_u ~ N(0, B_u) is the part of
unit u's error common to all its trees of the run (a GNSS bias; independent between units) and
C_i the covariance the unit reported. B_u = b_u I, b_u = offset_share x the median systematic
variance of the unit's trees (smallest eigenvalue; clipped so every C_i - B_u stays positive
definite). So each tree keeps its reported marginal covariance C_i: nothing is double counted
and nothing is claimed that the units did not say.

The least-squares (Gaussian posterior) solution over all s_k and o_u is found by eliminating the
s_k (block diagonal) and solving the small 2U x 2U system for the offsets; each s_k's covariance
includes the offsets' uncertainty. A unit with fewer than ``min_trees`` trees shared with other
units gets no offset (o_u = 0, B_u = 0: its trees keep C_i). A tree seen by one unit only is
z_i - o_u with covariance C_i - B_u + P_u: it, too, profits from the offset estimated elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Solution:
    """positions (K, 2) and covariances (K, 2, 2) of the clusters; per unit: offset (U, 2),
    its covariance (U, 2, 2), whether it was estimated (U,), trees shared with others (U,)."""

    positions: np.ndarray
    covariances: np.ndarray
    offsets: np.ndarray
    offset_cov: np.ndarray
    estimated: np.ndarray
    shared: np.ndarray


def _min_eig(c: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of each symmetric (n, 2, 2) matrix."""
    a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
    return 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)


def solve(
    z: np.ndarray,
    cov: np.ndarray,
    sys_share: np.ndarray,
    cluster: np.ndarray,
    unit: np.ndarray,
    n_clusters: int,
    n_units: int,
    offset_share: float,
    min_trees: int,
) -> Solution:
    """Solve the model above for members i (z (M, 2), cov (M, 2, 2), sys_share (M,) in [0, 1],
    cluster (M,) in [0, K), unit (M,) in [0, U)); deterministic (fixed summation order)."""
    m = len(z)
    k_of = np.bincount(cluster, minlength=n_clusters)
    multi = (k_of > 1)[cluster]
    shared = np.bincount(unit[multi], minlength=n_units)
    lam = _min_eig(cov)
    b = np.zeros(n_units)
    for u in range(n_units):
        sel = unit == u
        if offset_share <= 0 or shared[u] < min_trees or not sel.any():
            continue
        b[u] = min(offset_share * float(np.median(sys_share[sel] * lam[sel])),
                   0.9 * float(lam[sel].min()))
    est = np.flatnonzero(b > 0)
    n_cov = cov - b[unit][:, None, None] * np.eye(2)
    w = np.linalg.inv(n_cov)
    wz = np.einsum("mij,mj->mi", w, z)
    h = np.zeros((n_clusters, 2, 2))
    g = np.zeros((n_clusters, 2))
    np.add.at(h, cluster, w)
    np.add.at(g, cluster, wz)
    h_inv = np.linalg.inv(h)
    offsets = np.zeros((n_units, 2))
    offset_cov = np.zeros((n_units, 2, 2))
    positions = np.einsum("kij,kj->ki", h_inv, g)
    covariances = h_inv.copy()
    if est.size:
        e = est.size
        col = np.full(n_units, -1)
        col[est] = np.arange(e)
        sel = col[unit] >= 0
        wsum = np.zeros((n_clusters, e, 2, 2))
        wzu = np.zeros((n_clusters, e, 2))
        np.add.at(wsum, (cluster[sel], col[unit[sel]]), w[sel])
        np.add.at(wzu, (cluster[sel], col[unit[sel]]), wz[sel])
        # reduced information of the offsets: diag(sum_k Wsum_ku + B_u^-1) - sum_k Wsum H^-1 Wsum
        cross = np.einsum("kuij,kjl,kvlm->uvim", wsum, h_inv, wsum)
        big = -cross
        diag = wsum.sum(axis=0) + (1.0 / b[est])[:, None, None] * np.eye(2)
        big[np.arange(e), np.arange(e)] += diag
        h_oo = big.transpose(0, 2, 1, 3).reshape(2 * e, 2 * e)
        g_o = wzu.sum(axis=0) - np.einsum("kuij,kjl,kl->ui", wsum, h_inv, g)
        p_o = np.linalg.inv(h_oo)
        p_o = 0.5 * (p_o + p_o.T)
        o = (p_o @ g_o.reshape(-1)).reshape(e, 2)
        offsets[est] = o
        offset_cov[est] = p_o.reshape(e, 2, e, 2)[np.arange(e), :, np.arange(e), :]
        # s_k = H_k^-1 (g_k - sum_u Wsum_ku o_u); cov = H^-1 + M P_o M^T, M = H^-1 [Wsum_k.]
        positions = np.einsum("kij,kj->ki", h_inv, g - np.einsum("kuij,uj->ki", wsum, o))
        mk = np.einsum("kij,kujl->kiul", h_inv, wsum).reshape(n_clusters, 2, 2 * e)
        covariances = h_inv + np.einsum("kia,ab,kjb->kij", mk, p_o, mk)
    covariances = 0.5 * (covariances + covariances.transpose(0, 2, 1))
    assert positions.shape == (n_clusters, 2) and m == len(cluster)
    return Solution(positions, covariances, offsets, offset_cov, b > 0, shared)
