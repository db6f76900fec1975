"""Consensus against the single units and the truth (for the fleet test and the README figures).

    python tests/mesh_eval.py consensus.csv truth.csv inventory_u0.csv inventory_u1.csv ...

Trees are matched by position (nearest within ``gate_m``) in the shared site frame (every unit
and the truth use the same site origin). Position sigma of a tree: sqrt((se^2 + sn^2) / 2).
Coverage: the truth inside the 95 % ellipse (chi-square 2 dof) / inside +/- 1.96 sigma of DBH.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from edge.outputs.inventory import InventoryRow, read_inventory


def _pos_sigma(r: InventoryRow) -> float:
    return float(np.sqrt((r.sigma_east_m**2 + r.sigma_north_m**2) / 2))


def _nearest(rows: list[InventoryRow], e: float, n: float, gate_m: float) -> InventoryRow | None:
    best, dist = None, gate_m
    for r in rows:
        d = float(np.hypot(r.east_m - e, r.north_m - n))
        if d < dist:
            best, dist = r, d
    return best


def evaluate(consensus: Path, truth: Path, inventories: list[Path], gate_m: float = 0.5) -> dict:
    cons = read_inventory(consensus)
    invs = [read_inventory(p) for p in inventories]
    with open(truth, newline="", encoding="utf-8") as f:
        t = [(float(r["east_m"]), float(r["north_m"]), float(r["dbh_cm"]))
             for r in csv.DictReader(f)]
    tr = np.array(t)
    out: dict = {"trees": len(cons), "multi_unit": 0}
    ratios_pos, ratios_dbh = [], []
    cover = {"multi": [[], []], "single": [[], []]}
    for r in cons:
        d = np.hypot(tr[:, 0] - r.east_m, tr[:, 1] - r.north_m)
        i = int(d.argmin())
        kind = "multi" if len(r.units) > 1 else "single"
        if d[i] < gate_m:
            res = np.array([r.east_m - tr[i, 0], r.north_m - tr[i, 1]])
            cover[kind][0].append(float(res @ np.linalg.solve(r.cov_en, res)) <= 5.991)
            cover[kind][1].append(abs(r.dbh_cm - tr[i, 2]) <= 1.96 * r.sigma_dbh_cm)
        if kind == "multi":
            out["multi_unit"] += 1
            singles = [m for inv in invs if (m := _nearest(inv, r.east_m, r.north_m, gate_m))]
            if singles:
                ratios_pos.append(_pos_sigma(r) / min(_pos_sigma(m) for m in singles))
                ratios_dbh.append(r.sigma_dbh_cm / min(m.sigma_dbh_cm for m in singles))
    out["sigma_ratio_pos"] = ratios_pos
    out["sigma_ratio_dbh"] = ratios_dbh
    for kind, (p, dd) in cover.items():
        out[f"{kind}_matched"] = len(p)
        out[f"{kind}_position_coverage_95"] = float(np.mean(p)) if p else None
        out[f"{kind}_dbh_coverage_95"] = float(np.mean(dd)) if dd else None
    single_cov, single_dbh = [], []
    for inv in invs:
        for r in inv:
            d = np.hypot(tr[:, 0] - r.east_m, tr[:, 1] - r.north_m)
            i = int(d.argmin())
            if d[i] < gate_m:
                res = np.array([r.east_m - tr[i, 0], r.north_m - tr[i, 1]])
                single_cov.append(float(res @ np.linalg.solve(r.cov_en, res)) <= 5.991)
                single_dbh.append(abs(r.dbh_cm - tr[i, 2]) <= 1.96 * r.sigma_dbh_cm)
    out["units_position_coverage_95"] = float(np.mean(single_cov)) if single_cov else None
    out["units_dbh_coverage_95"] = float(np.mean(single_dbh)) if single_dbh else None
    return out


if __name__ == "__main__":
    res = evaluate(Path(sys.argv[1]), Path(sys.argv[2]), [Path(p) for p in sys.argv[3:]])
    for key in ("sigma_ratio_pos", "sigma_ratio_dbh"):
        v = np.array(res.pop(key))
        res[key + "_median"] = float(np.median(v)) if v.size else None
        res[key + "_max"] = float(v.max()) if v.size else None
    print(json.dumps(res, indent=1))
