"""Comparison of a new inventory with an accepted one (``edge replay --expect OLD.csv``).

Trees are matched one-to-one by horizontal position (``scipy.optimize.linear_sum_assignment`` on
the distance, pairs further apart than ``match_radius_m`` are not matched). Then, with
``tolerance`` as a number of sigmas:

- a DBH change is a regression when |dbh_new - dbh_old| > tolerance * max(sigma_old, sigma_new);
- a position change when its Mahalanobis distance under the mean of the two covariances exceeds
  ``tolerance``;
- an accepted tree with no match is ``missing``, a new tree with no match is ``added``: both are
  regressions (the inventory changed beyond the sigmas; accept the new one to move on).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from edge.outputs.inventory import InventoryRow
from edge.outputs.matching import match_points

DEFAULT_TOLERANCE = 1.0
DEFAULT_MATCH_RADIUS_M = 0.5


@dataclass(frozen=True)
class TreeChange:
    """One difference: kind is 'missing', 'added', 'dbh' or 'moved'; sigmas is the change in
    units of the judging sigma (nan for missing/added)."""

    kind: str
    old: InventoryRow | None
    new: InventoryRow | None
    sigmas: float = math.nan

    def describe(self) -> str:
        o, n = self.old, self.new
        if self.kind == "missing" and o is not None:
            return (
                f"missing  tree {o.tree_id} at E {o.east_m:.3f} N {o.north_m:.3f} "
                f"(dbh {o.dbh_cm:.2f} cm) has no match in the new inventory"
            )
        if self.kind == "added" and n is not None:
            return (
                f"added    tree {n.tree_id} at E {n.east_m:.3f} N {n.north_m:.3f} "
                f"(dbh {n.dbh_cm:.2f} cm) is not in the accepted inventory"
            )
        assert o is not None and n is not None
        if self.kind == "dbh":
            return (
                f"dbh      tree {o.tree_id} -> {n.tree_id}: {o.dbh_cm:.2f} -> {n.dbh_cm:.2f} cm "
                f"({n.dbh_cm - o.dbh_cm:+.2f} cm = {self.sigmas:.1f} sigma)"
            )
        dist = math.hypot(n.east_m - o.east_m, n.north_m - o.north_m)
        return (
            f"moved    tree {o.tree_id} -> {n.tree_id}: {dist:.3f} m "
            f"(E {n.east_m - o.east_m:+.3f} N {n.north_m - o.north_m:+.3f}) = "
            f"{self.sigmas:.1f} sigma"
        )


@dataclass(frozen=True)
class InventoryDiff:
    """The result of :func:`compare_inventories`."""

    n_old: int
    n_new: int
    matched: int
    tolerance: float
    changes: tuple[TreeChange, ...] = field(default_factory=tuple)

    @property
    def regressed(self) -> bool:
        return bool(self.changes)

    def format(self) -> str:
        """A readable report, one line per difference."""
        head = (
            f"{self.n_old} accepted trees, {self.n_new} new, {self.matched} matched; "
            f"tolerance {self.tolerance:g} sigma"
        )
        if not self.changes:
            return f"inventory OK: {head}"
        lines = [f"inventory REGRESSED: {len(self.changes)} differences ({head})"]
        lines += ["  " + c.describe() for c in self.changes]
        return "\n".join(lines)


def match_by_position(
    a: Sequence[InventoryRow], b: Sequence[InventoryRow], radius_m: float
) -> list[tuple[int, int]]:
    """One-to-one (index in a, index in b) pairs closer than ``radius_m``, sorted."""
    pa = np.array([[r.east_m, r.north_m] for r in a]).reshape(-1, 2)
    pb = np.array([[r.east_m, r.north_m] for r in b]).reshape(-1, 2)
    return match_points(pa, pb, radius_m)


def compare_inventories(
    old_rows: Sequence[InventoryRow],
    new_rows: Sequence[InventoryRow],
    tolerance: float = DEFAULT_TOLERANCE,
    *,
    match_radius_m: float = DEFAULT_MATCH_RADIUS_M,
) -> InventoryDiff:
    """Judge ``new_rows`` against the accepted ``old_rows`` (see the module docstring)."""
    if tolerance < 0:
        raise ValueError("tolerance must be >= 0 (a number of sigmas)")
    old = sorted(old_rows, key=lambda r: r.tree_id)
    new = sorted(new_rows, key=lambda r: r.tree_id)
    pairs = match_by_position(old, new, match_radius_m)
    changes: list[TreeChange] = []
    for i, j in pairs:
        o, n = old[i], new[j]
        sigma_dbh = max(o.sigma_dbh_cm, n.sigma_dbh_cm, 1e-9)
        dbh_sigmas = abs(n.dbh_cm - o.dbh_cm) / sigma_dbh
        if dbh_sigmas > tolerance:
            changes.append(TreeChange("dbh", o, n, dbh_sigmas))
        d = np.array([n.east_m - o.east_m, n.north_m - o.north_m])
        cov = 0.5 * (o.cov_en + n.cov_en) + np.eye(2) * 1e-12
        pos_sigmas = float(np.sqrt(d @ np.linalg.solve(cov, d)))
        if pos_sigmas > tolerance:
            changes.append(TreeChange("moved", o, n, pos_sigmas))
    matched_old = {i for i, _ in pairs}
    matched_new = {j for _, j in pairs}
    changes += [TreeChange("missing", o, None) for i, o in enumerate(old) if i not in matched_old]
    changes += [TreeChange("added", None, n) for j, n in enumerate(new) if j not in matched_new]
    return InventoryDiff(len(old), len(new), len(pairs), tolerance, tuple(changes))
