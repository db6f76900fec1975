"""Detection, DBH and position calibration by the stems' lean, or by how close tall
undergrowth stands to them, pooled over replays of simulated drives.

Usage (from the repository root, in the venv)::

    python tests/coverage_by_lean.py OUT_DIR:DRIVE_DIR:SEED [...] [--max-lean-deg 15] [--range 15]
        [--by lean|undergrowth]

Each argument pairs an ``edge replay`` output folder (its inventory.csv) with the ``edge
simulate`` folder (its truth.csv) and the seed it was simulated with (the stems' leans and the
shrubs come from the scene, which the seed and ``--max-lean-deg`` determine; the drives must use
the default plot settings). Trees are matched as ``edge evaluate`` matches them; for the trees
within ``--range`` m of the path it prints, per bin and over all: the trees, the share found (and
within 6 m), DBH MAE, bias and 95 % coverage, the median position error and the 95 % ellipse
coverage. The bins are of the lean (deg) or, with ``--by undergrowth``, of the gap (m) between
the bark and the nearest shrub that reaches above breast height (negative: the shrub's
ellipsoid takes the stem in).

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

BINS = {"lean": ((0.0, 3.0, 6.0, 9.0, 12.0, 90.0), "deg"),
        "undergrowth": ((-9.0, 0.0, 0.3, 1.0, 99.0), "m")}
CHI2_95_2DOF = 5.991
BREAST_HEIGHT_M = 1.3


def tree_keys(seed: int, max_lean_deg: float, by: str) -> dict[int, float]:
    """Each stem's lean (deg) or the gap (m) from its bark to the nearest shrub taller than
    breast height (99 where there is none)."""
    scene = make_scene(seed, max_lean_deg=max_lean_deg)
    if by == "lean":
        return {s.tree_id: float(np.degrees(s.lean_rad)) for s in scene.stems}
    tall = [sh for sh in scene.shrubs if sh.height_m > BREAST_HEIGHT_M]
    centres = np.array([np.ravel(sh.center_enu)[:2] for sh in tall]).reshape(-1, 2)
    radii = np.array([sh.radius_m for sh in tall])
    keys = {}
    for s in scene.stems:
        gap = np.hypot(*(centres - np.ravel(s.position_enu)[:2]).T) - radii - s.dbh_cm / 200
        keys[s.tree_id] = float(gap.min()) if gap.size else 99.0
    return keys


def rows_of(out_dir: str, drive_dir: str, seed: int, max_lean_deg: float, range_m: float,
            by: str = "lean"):
    """(n, 7): the tree's key (:func:`tree_keys`), distance from the path (m), found (0/1), DBH
    error (cm), DBH sigma (cm), position error (m), squared Mahalanobis distance of the position
    error."""
    key = tree_keys(seed, max_lean_deg, by)
    truth = read_truth(f"{drive_dir}/truth.csv")
    inv = read_inventory(f"{out_dir}/inventory.csv")
    p_inv, p_truth = common_plane(inv, truth)
    found = {j: i for i, j in match_points(p_inv, p_truth, DEFAULT_GATE_M)}
    rows = []
    for j, t in enumerate(truth):
        if t.min_path_dist_m > range_m:
            continue
        row = [key[int(t.tree_id)], t.min_path_dist_m, 0.0] + [np.nan] * 4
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
    parser.add_argument("--by", choices=sorted(BINS), default="lean")
    args = parser.parse_args(argv)
    r = np.vstack([rows_of(out, drive, int(seed), args.max_lean_deg, args.range_m, args.by)
                   for out, drive, seed in (run.rsplit(":", 2) for run in args.runs)])
    if not len(r) or not r[:, 2].any():
        print("no matched trees")
        return 1
    edges, unit = BINS[args.by]
    print(f"all              {summary(r)}")
    for lo, hi in itertools.pairwise(edges):
        sel = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if sel.any() and r[sel, 2].any():
            print(f"{lo:5.1f} to {hi:<4.1f} {unit:3s} {summary(r[sel])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
