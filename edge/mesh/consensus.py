"""The consensus map: a pure, deterministic function of the set of latest summaries.

1. Inputs sorted by (unit, tree_id), converted from the quantized wire records by the one
   conversion :func:`edge.mesh.wire.to_values` (a unit's own trees go through the codec too), so
   every unit fuses identical numbers in the identical order.
2. Association across units: pairs of trees of different units within ``gate_max_distance_m``
   (a KD-tree) whose squared Mahalanobis distance on (east, north, dbh), covariance C_a + C_b,
   passes the chi-square (3 dof) gate; pairs taken by increasing distance (ties by index), two
   clusters joined only when they share no unit (one unit never sees one tree twice). Positions
   are corrected by the current unit offsets; association and offsets are iterated twice.
3. Positions and offsets: :func:`edge.mesh.offsets.solve` (independent errors between units, so
   fusing them counts no evidence twice; a unit's common GNSS offset estimated from the shared
   trees and removed).
4. DBH: information-weighted mean. Part of the systematic DBH error is common to every unit
   that sees one stem (its shape against the girth DBH, the correction model's error); an
   error common to all of them can be no larger than the smallest systematic variance among
   them, so ``dbh_shared_share`` x that minimum is kept as a floor that is not averaged down,
   and the rest of each unit's variance (its view, calibration, pose; independent between
   units) is fused. The consensus sigma is therefore never above the best single unit's.
5. Trees seen by one unit are kept. Consensus ids are 1..K in the order of each cluster's first
   member (unit, tree_id); ``units`` lists the contributing units, ``n_obs`` sums theirs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import gammaincinv  # chi2.ppf(p, k) = 2 gammaincinv(k / 2, p)

from edge.fusion.estimate import TreeEstimate
from edge.mesh.config import MeshConfig
from edge.mesh.offsets import Solution, solve
from edge.mesh.state import Snapshot
from edge.mesh.wire import based_on_of, to_values


@dataclass(frozen=True)
class UnitOffset:
    """A unit's estimated GNSS offset (site ENU m, to be subtracted from its trees) and its
    1-sigma; ``estimated`` False when too few shared trees; ``shared``: its trees seen also by
    others."""

    unit: str
    east_m: float
    north_m: float
    sigma_east_m: float
    sigma_north_m: float
    estimated: bool
    shared: int
    trees: int


@dataclass(frozen=True)
class Consensus:
    """The consensus trees (site ENU) and the per-unit offsets."""

    trees: list[TreeEstimate]
    offsets: list[UnitOffset]


def _clusters(z, cov, dbh, var_dbh, unit, n_units, gate_d2, max_d) -> np.ndarray:
    """Cluster label (0..K-1, ordered by first member) of each member."""
    m = len(z)
    parent = np.arange(m)
    if m > 1:
        pairs = cKDTree(z).query_pairs(r=max_d, output_type="ndarray")
        if len(pairs):
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
            a, b = pairs[:, 0], pairs[:, 1]
            keep = unit[a] != unit[b]
            a, b = a[keep], b[keep]
            c = np.zeros((len(a), 3, 3))
            c[:, :2, :2] = cov[a] + cov[b]
            c[:, 2, 2] = var_dbh[a] + var_dbh[b]
            nu = np.column_stack([z[a] - z[b], dbh[a] - dbh[b]])
            d2 = np.einsum("ki,ki->k", nu, np.linalg.solve(c, nu[:, :, None])[:, :, 0])
            ok = d2 <= gate_d2
            a, b, d2 = a[ok], b[ok], d2[ok]
            order = np.lexsort((b, a, d2))
            masks = [1 << int(u) for u in unit]  # units in each root's cluster
            if n_units > 60:
                masks = [frozenset([int(u)]) for u in unit]  # type: ignore[misc]

            def root(i: int) -> int:
                while parent[i] != i:
                    parent[i] = parent[parent[i]]
                    i = int(parent[i])
                return i

            # sequential by nature (union-find over sorted pairs); pairs number ~ trees
            for p in order:
                ra, rb = root(int(a[p])), root(int(b[p]))
                if ra == rb or (masks[ra] & masks[rb]):
                    continue
                lo, hi = min(ra, rb), max(ra, rb)
                parent[hi] = lo
                masks[lo] = masks[lo] | masks[hi]
    roots = np.array([_find(parent, i) for i in range(m)], dtype=np.int64)
    _, first, label = np.unique(roots, return_index=True, return_inverse=True)
    # order clusters by first member
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[label]


def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        i = int(parent[i])
    return i


def reconcile(snapshot: Snapshot, config: MeshConfig) -> Consensus:
    """The consensus of a snapshot (see the module docstring)."""
    names = sorted(set(snapshot.units))
    unit = np.array([names.index(u) for u in snapshot.units], dtype=np.int64)
    n_units = len(names)
    if len(snapshot.records) == 0:
        return Consensus([], [])
    v = to_values(snapshot.records, snapshot.base_ns)
    z = np.column_stack([v.east_m, v.north_m])
    gate_d2 = float(2 * gammaincinv(1.5, config.gate_probability))
    offsets = np.zeros((n_units, 2))
    sol: Solution | None = None
    label = np.zeros(len(z), dtype=np.int64)
    for _ in range(2):
        zc = z - offsets[unit]
        label = _clusters(zc, v.cov_en, v.dbh_cm, v.var_dbh, unit, n_units, gate_d2,
                          config.gate_max_distance_m)
        k = int(label.max()) + 1
        sol = solve(z, v.cov_en, v.sys_pos, label, unit, k, n_units, config.offset_share,
                    config.offset_min_trees)
        offsets = sol.offsets
    assert sol is not None
    k = int(label.max()) + 1
    # DBH: the part common to every unit's view of the stem (at most the smallest systematic
    # variance among them) is kept as a floor, the rest is fused as independent
    common = np.full(k, np.inf)
    np.minimum.at(common, label, config.dbh_shared_share * v.sys_dbh * v.var_dbh)
    r = np.maximum(v.var_dbh - common[label], 1e-6 * v.var_dbh)
    w = 1.0 / r
    sw = np.bincount(label, weights=w, minlength=k)
    dbh = np.bincount(label, weights=w * v.dbh_cm, minlength=k) / sw
    var_dbh = 1.0 / sw + common
    n_obs = np.bincount(label, weights=v.n_obs, minlength=k).astype(np.int64)
    first = np.full(k, np.iinfo(np.int64).max)
    last = np.full(k, np.iinfo(np.int64).min)
    np.minimum.at(first, label, v.first_ns)
    np.maximum.at(last, label, v.last_ns)
    flags = np.zeros(k, dtype=np.int64)
    np.bitwise_or.at(flags, label, v.flags)
    members: list[list[int]] = [[] for _ in range(k)]
    for i, lab in enumerate(label.tolist()):
        members[lab].append(int(unit[i]))
    trees = []
    for c in range(k):
        cov = sol.covariances[c].copy()
        cov.setflags(write=False)
        trees.append(
            TreeEstimate(
                tree_id=c + 1,
                east_m=float(sol.positions[c, 0]),
                north_m=float(sol.positions[c, 1]),
                cov_en=cov,
                dbh_cm=float(dbh[c]),
                sigma_dbh_cm=float(np.sqrt(var_dbh[c])),
                n_obs=int(n_obs[c]),
                based_on=based_on_of(int(flags[c])),
                first_seen_ns=int(first[c]),
                last_seen_ns=int(last[c]),
                units=tuple(names[u] for u in sorted(set(members[c]))),
            )
        )
    counts = np.bincount(unit, minlength=n_units)
    out_offsets = [
        UnitOffset(
            names[u],
            float(sol.offsets[u, 0]),
            float(sol.offsets[u, 1]),
            float(np.sqrt(sol.offset_cov[u, 0, 0])),
            float(np.sqrt(sol.offset_cov[u, 1, 1])),
            bool(sol.estimated[u]),
            int(sol.shared[u]),
            int(counts[u]),
        )
        for u in range(n_units)
    ]
    return Consensus(trees, out_offsets)
