"""compare_inventories: the regression check behind ``edge replay --expect``."""

from __future__ import annotations

import dataclasses

import numpy as np

from edge.fusion import TreeEstimate
from edge.outputs.compare import compare_inventories
from edge.outputs.inventory import format_inventory, parse_inventory, rows_from_trees

ORIGIN = (61.5, 23.75, 120.0)


def _rows():
    trees = [
        TreeEstimate(
            tree_id=i,
            east_m=4.0 * i,
            north_m=1.0,
            cov_en=np.diag([0.02**2, 0.02**2]),
            dbh_cm=20.0 + i,
            sigma_dbh_cm=0.8,
            n_obs=40,
            based_on="circle+lidar",
            first_seen_ns=1_780_000_000_000_000_000,
            last_seen_ns=1_780_000_009_000_000_000,
            units=("u1",),
        )
        for i in range(1, 11)
    ]
    # through the CSV text, as the CLI sees them
    return parse_inventory(format_inventory(rows_from_trees(trees, ORIGIN)), "old.csv")


def test_identical_inventories_pass():
    old = _rows()
    diff = compare_inventories(old, list(old), 1.0)
    assert not diff.regressed
    assert diff.matched == 10
    assert diff.format().startswith("inventory OK")


def test_renumbered_trees_and_small_changes_within_tolerance_pass():
    old = _rows()
    new = [
        dataclasses.replace(
            r, tree_id=100 + r.tree_id, dbh_cm=r.dbh_cm + 0.5, east_m=r.east_m + 0.01
        )
        for r in reversed(old)
    ]
    diff = compare_inventories(old, new, 1.0)
    assert not diff.regressed, diff.format()


def test_dbh_jump_beyond_tolerance_is_flagged_with_the_tree():
    old = _rows()
    new = [dataclasses.replace(r, dbh_cm=r.dbh_cm + 3.0) if r.tree_id == 4 else r for r in old]
    diff = compare_inventories(old, new, 2.0)
    assert diff.regressed
    (change,) = diff.changes
    assert change.kind == "dbh" and change.old.tree_id == 4
    assert abs(change.sigmas - 3.0 / 0.8) < 1e-9
    text = diff.format()
    assert "REGRESSED" in text and "tree 4" in text and "24.00 -> 27.00 cm" in text
    assert not compare_inventories(old, new, 4.0).regressed  # 3.75 sigma < 4


def test_missing_added_and_moved_trees_are_flagged():
    old = _rows()
    new = [r for r in old if r.tree_id != 7]
    new = [dataclasses.replace(r, north_m=r.north_m + 0.1) if r.tree_id == 2 else r for r in new]
    new.append(dataclasses.replace(old[0], tree_id=99, east_m=100.0))
    diff = compare_inventories(old, new, 1.0)
    kinds = sorted((c.kind, (c.old or c.new).tree_id) for c in diff.changes)
    assert kinds == [("added", 99), ("missing", 7), ("moved", 2)]
    text = diff.format()
    assert "missing  tree 7" in text and "added    tree 99" in text and "moved    tree 2" in text
