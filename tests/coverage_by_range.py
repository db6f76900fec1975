"""DBH calibration by the stems' distance from the path, pooled over replays.

Usage (from the repository root, in the venv)::

    python tests/coverage_by_range.py OUT_DIR:TRUTH.csv [OUT_DIR:TRUTH.csv ...] [--range 15]

Each argument pairs an ``edge replay`` output folder (its inventory.csv) with the drive's
truth.csv. Trees are matched as ``edge evaluate`` matches them (0.5 m gate, common tangent
plane); for the matched trees within ``--range`` m of the path it prints, per distance bin and
over all: the trees, the 95 % DBH coverage, the rms of error / sigma (1 for honest sigmas), the
MAE, the median sigma and the bias (cm).

Not a test (pytest collects ``test_*.py`` only): a measuring tool for the README's figures.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from edge.outputs.evaluate import DEFAULT_GATE_M, Z95, common_plane, read_truth
from edge.outputs.inventory import read_inventory
from edge.outputs.matching import match_points

BINS_M = (0.0, 4.0, 6.0, 9.0, 12.0, 15.0)


def matched(inventory_csv: str, truth_csv: str, range_m: float) -> np.ndarray:
    """(n, 3): distance from the path (m), DBH error (cm) and DBH sigma (cm) of each matched
    tree within range_m."""
    truth = read_truth(truth_csv)
    inv = sorted(read_inventory(inventory_csv), key=lambda r: r.tree_id)
    p_inv, p_truth = common_plane(inv, truth)
    rows = [(truth[j].min_path_dist_m, inv[i].dbh_cm - truth[j].dbh_cm, inv[i].sigma_dbh_cm)
            for i, j in match_points(p_inv, p_truth, DEFAULT_GATE_M)
            if truth[j].min_path_dist_m <= range_m]
    return np.array(rows, dtype=float).reshape(-1, 3)


def summary(rows: np.ndarray) -> str:
    z = rows[:, 1] / rows[:, 2]
    return (f"n={len(rows):4d}  coverage={np.mean(np.abs(z) <= Z95):.3f}  "
            f"z_rms={np.sqrt(np.mean(z**2)):.2f}  mae={np.mean(np.abs(rows[:, 1])):.2f}  "
            f"sigma={np.median(rows[:, 2]):.2f}  bias={np.mean(rows[:, 1]):+.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="OUT_DIR:TRUTH.csv")
    parser.add_argument("--range", type=float, default=15.0, dest="range_m")
    args = parser.parse_args(argv)
    rows = np.vstack([matched(f"{out}/inventory.csv", truth, args.range_m)
                      for out, truth in (run.rsplit(":", 1) for run in args.runs)])
    if not len(rows):
        print("no matched trees")
        return 1
    print(f"all        {summary(rows)}")
    edges = [b for b in BINS_M if b < args.range_m] + [args.range_m]
    for lo, hi in itertools.pairwise(edges):
        sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if sel.any():
            print(f"{lo:4.0f}-{hi:<4.0f} m  {summary(rows[sel])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
