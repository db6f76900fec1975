"""Detection, DBH and position calibration by the stems' lean, pooled over replays of
simulated drives.

Usage (from the repository root, in the venv)::

    python tests/coverage_by_lean.py OUT_DIR:DRIVE_DIR:SEED [...] [--max-lean-deg 15] [--range 15]

Each argument pairs an ``edge replay`` output folder (its inventory.csv) with the ``edge
simulate`` folder (its truth.csv) and the seed it was simulated with (the stems' leans come from
the scene, which the seed and ``--max-lean-deg`` determine; the drives must use the default plot
settings). Trees are matched as ``edge evaluate`` matches them; for the trees within ``--range``
m of the path it prints, per lean bin and over all: the trees, the share found (and within 6 m),
DBH MAE, bias and 95 % coverage, the median position error and the 95 % ellipse coverage.

Not a test (pytest collects ``test_*.py`` only): a measuring tool for the README's figures.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from edge.outputs.evaluate import DEFAULT_GATE_M, Z95, common_plane, read_truth
from edge.outputs.inventory import read_inventory
from edge.outputs.matching import match_points
from edge.sim.scene import make_scene

BINS_DEG = (0.0, 3.0, 6.0, 9.0, 12.0, 90.0)
CHI2_95_2DOF = 5.991


def rows_of(out_dir: str, drive_dir: str, seed: int, max_lean_deg: float, range_m: float):
    """(n, 7): lean (deg), distance from the path (m), found (0/1), DBH error (cm), DBH sigma
    (cm), position error (m), squared Mahalanobis distance of the position error."""
    lean = {s.tree_id: np.degrees(s.lean_rad)
            for s in make_scene(seed, max_lean_deg=max_lean_deg).stems}
    truth = read_truth(f"{drive_dir}/truth.csv")
    inv = read_inventory(f"{out_dir}/inventory.csv")
    p_inv, p_truth = common_plane(inv, truth)
    found = {j: i for i, j in match_points(p_inv, p_truth, DEFAULT_GATE_M)}
    rows = []
    for j, t in enumerate(truth):
        if t.min_path_dist_m > range_m:
            continue
        row = [lean[int(t.tree_id)], t.min_path_dist_m, 0.0] + [np.nan] * 4
        if (i := found.get(j)) is not None:
            e = p_inv[i] - p_truth[j]
            row[2:] = [1.0, inv[i].dbh_cm - t.dbh_cm, inv[i].sigma_dbh_cm, float(np.hypot(*e)),
                       float(e @ np.linalg.solve(inv[i].cov_en, e))]
        rows.append(row)
    return np.array(rows, dtype=float).reshape(-1, 7)


def summary(r: np.ndarray) -> str:
    near = r[:, 1] <= 6.0
    f = r[r[:, 2] == 1]
    z = f[:, 3] / f[:, 4]
    return (f"n={len(r):4d}  found={r[:, 2].mean():.2f} (within 6 m "
            f"{r[near, 2].mean() if near.any() else float('nan'):.2f})  "
            f"mae={np.mean(np.abs(f[:, 3])):.2f}  bias={np.mean(f[:, 3]):+.2f}  "
            f"dbh_cov={np.mean(np.abs(z) <= Z95):.2f}  pos_err={100 * np.median(f[:, 5]):.1f} cm  "
            f"pos_cov={np.mean(f[:, 6] <= CHI2_95_2DOF):.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="OUT_DIR:DRIVE_DIR:SEED")
    parser.add_argument("--max-lean-deg", type=float, default=15.0)
    parser.add_argument("--range", type=float, default=15.0, dest="range_m")
    args = parser.parse_args(argv)
    r = np.vstack([rows_of(out, drive, int(seed), args.max_lean_deg, args.range_m)
                   for out, drive, seed in (run.rsplit(":", 2) for run in args.runs)])
    if not len(r) or not r[:, 2].any():
        print("no matched trees")
        return 1
    print(f"all           {summary(r)}")
    for lo, hi in itertools.pairwise(BINS_DEG):
        sel = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if sel.any() and r[sel, 2].any():
            print(f"{lo:4.0f}-{hi:<4.0f} deg  {summary(r[sel])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
