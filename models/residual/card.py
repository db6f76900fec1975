"""The model card's before/after table: held-out simulated recordings through the pipeline, the
inventory without and with the residual correction, pooled over the runs' trees.

Each recording is replayed once with the correction off; the same observations, corrected
offline (edge.measure.correction.apply_correction, what measure_stem does with the correction
on), are fused again by a fresh TreeMap in the pipeline's batches (one per measurement window).
Trees are matched to truth.csv as `edge evaluate` does (lat/lon, 0.5 m gate) within --range of
the path. Figures (cm): MAE, RMSE, R2, MRE (%), bias, and the 95 % DBH coverage. The row
"circle_fit" fuses every observation's uncorrected circle fit instead (the pipeline's robust
circle fit before the short-arc debias, features' circle_fit_dbh_cm; same weights and sigmas).
The row "paper_plain_median" is the residual-learning paper's uncorrected pipeline: its plain
circle fit, median over each true tree's readings (paper_baseline; within --range too).

    python models/residual/card.py /tmp/pool/fixed_s104 ... --range 6 --out card.json

With ``--by-arc`` it prints the per-observation table of the one-sided test instead: the paper's
plain circle fit, the pipeline's circle fit, the reconciled and the corrected DBH MAE / bias by
the arc the circle fit covers (model card README).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from itertools import groupby
from pathlib import Path

import numpy as np

from edge.fusion.treemap import TreeMap
from edge.measure.correction import apply_correction, corrector_for
from edge.outputs.evaluate import Z95, common_plane, evaluate, read_truth
from edge.outputs.inventory import rows_from_trees, write_inventory
from edge.outputs.matching import match_points
from edge.pipeline.config import EdgeConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dataset import cached_observations


def pairs(rows, truth, range_m: float, gate_m: float = 0.5):
    """(estimate, sigma, true) DBH arrays (cm) of the matched trees within range_m of the path."""
    p_inv, p_truth = common_plane(rows, truth)
    est, sig, true = [], [], []
    for i, j in match_points(p_inv, p_truth, gate_m):
        if truth[j].min_path_dist_m <= range_m:
            est.append(rows[i].dbh_cm)
            sig.append(rows[i].sigma_dbh_cm)
            true.append(truth[j].dbh_cm)
    return np.array(est), np.array(sig), np.array(true)


def figures(est: np.ndarray, true: np.ndarray, sig: np.ndarray | None = None) -> dict:
    e = est - true
    ss_tot = float(np.sum((true - true.mean()) ** 2))
    out = {"n": len(e), "mae_cm": float(np.mean(np.abs(e))),
           "rmse_cm": float(np.sqrt(np.mean(e**2))), "r2": float(1 - np.sum(e**2) / ss_tot),
           "mre_pct": float(100 * np.mean(np.abs(e) / true)), "bias_cm": float(np.mean(e))}
    if sig is not None:
        out["coverage95"] = float(np.mean(np.abs(e) <= Z95 * sig))
    return out


def paper_baseline(run: Path, config: EdgeConfig, cache: Path | None, range_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(estimate, true) DBH arrays (cm), one per true tree within range_m of the path: the
    median of the paper's plain circle fit over the tree's readings (seeds/001's baseline with
    its residual-median filter, uncorrected). The readings are grouped by their true tree
    (dataset.rows_of), which favours this baseline: no reading is assigned to the wrong tree."""
    from dataset import rows_of

    far = {t.tree_id for t in read_truth(run / "truth.csv") if t.min_path_dist_m > range_m}
    by_tree: dict[object, list] = {}
    for r in rows_of(run, config, cache):
        if r["tree_id"] not in far and np.isfinite(r.get("plain_circle_dbh_cm", np.nan)):
            by_tree.setdefault(r["tree_id"], []).append(r)
    est = [float(np.median([r["plain_circle_dbh_cm"] for r in rs])) for rs in by_tree.values()]
    true = [float(rs[0]["true_dbh_cm"]) for rs in by_tree.values()]
    return np.array(est), np.array(true)


ARC_BINS_DEG = ((0.0, 120.0), (120.0, 150.0), (150.0, 360.0), (0.0, 360.0))


def by_arc(runs, config, cache, corrector) -> list[dict]:
    """Per observation (dataset.rows_of: each matched to its true tree), by the arc the circle
    fit covers: MAE and bias (cm) of the paper's plain circle fit (features'
    plain_circle_dbh_cm, from ``[measure] baseline_features``), the pipeline's uncorrected circle
    fit (circle_fit_dbh_cm: before the short-arc debias), the reconciled (uncorrected) DBH and
    the corrected one, and the MAE ratios of the last two to the first two (the issue's
    one-sided test)."""
    from dataset import rows_of

    from edge.measure.correction import model_inputs

    rows = [r for run in runs for r in rows_of(run, config, cache)]
    if not rows:
        return []
    true = np.array([r["true_dbh_cm"] for r in rows])
    unc = np.array([r["uncorrected_dbh_cm"] for r in rows])
    circ = np.array([r["circle_fit_dbh_cm"] for r in rows])
    plain = np.array([r.get("plain_circle_dbh_cm", np.nan) for r in rows])
    arc = np.array([r["arc_deg"] for r in rows])
    x = np.stack([model_inputs(u, r) for u, r in zip(unc, rows, strict=True)])
    mu, _, _ = corrector.predict(x)
    out = []
    for lo, hi in ARC_BINS_DEG:
        m = (arc >= lo) & (arc < hi + 1e-9)
        if not m.any():
            continue
        row: dict[str, float] = {"arc_low_deg": lo, "arc_high_deg": hi, "n": int(m.sum())}
        for key, est in (("plain", plain), ("circle", circ), ("reconciled", unc),
                         ("corrected", unc + mu)):
            e = est[m] - true[m]
            row[f"{key}_mae_cm"] = float(np.nanmean(np.abs(e)))
            row[f"{key}_bias_cm"] = float(np.nanmean(e))
        row["plain_failed"] = int(np.isnan(plain[m]).sum())
        for key in ("reconciled", "corrected"):
            for base in ("plain", "circle"):
                row[f"{key}_over_{base}"] = row[f"{key}_mae_cm"] / row[f"{base}_mae_cm"]
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--range", type=float, default=6.0, dest="range_m")
    ap.add_argument("--model", default="", help="ONNX file (default: the repository's)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--cache", type=Path, default=None, help="dataset.py --cache folder")
    ap.add_argument("--inventories", type=Path, default=None,
                    help="also write DIR/<run>_<circle|off|on>.csv (inventory.csv format)")
    ap.add_argument("--by-arc", action="store_true",
                    help="per-observation table by circle-fit arc instead (one-sided views)")
    args = ap.parse_args(argv)
    base = EdgeConfig()
    config = replace(base, measure=replace(base.measure, correction_enabled=False,
                                           baseline_features=True))
    corrector = corrector_for(True, args.model)
    if args.by_arc:
        table = by_arc(args.runs, config, args.cache, corrector)
        text = json.dumps({"runs": [r.name for r in args.runs], "by_arc": table}, indent=1)
        if args.out:
            args.out.write_text(text + "\n")
        print(text)
        return
    pooled: dict[str, list] = {"circle": [], "off": [], "on": []}
    per_run: dict[str, dict] = {}
    baseline = [paper_baseline(run, config, args.cache, args.range_m) for run in args.runs]
    for run in args.runs:
        truth = read_truth(run / "truth.csv")
        obs, site = cached_observations(run, config, args.cache)
        if site is None:
            continue
        maps = {k: TreeMap(config.fusion) for k in pooled}
        for _, batch in groupby(obs, key=lambda o: o.t_ns):
            batch = list(batch)
            maps["circle"].update(
                [replace(o, dbh_cm=o.features["circle_fit_dbh_cm"]) for o in batch])
            maps["off"].update(batch)
            maps["on"].update([apply_correction(o, corrector) for o in batch])
        per_run[run.name] = {}
        for key, tm in maps.items():
            rows = rows_from_trees(tm.trees(), site.origin)
            if args.inventories:
                args.inventories.mkdir(parents=True, exist_ok=True)
                write_inventory(args.inventories / f"{run.name}_{key}.csv", rows)
            pooled[key].append(pairs(rows, truth, args.range_m))
            per_run[run.name][key] = evaluate(rows, truth, range_m=args.range_m).to_dict()
    table = {}
    for key, label in (("circle", "circle_fit"), ("off", "uncorrected"), ("on", "corrected")):
        est, sig, true = (np.concatenate(v) for v in zip(*pooled[key], strict=True))
        table[label] = figures(est, true, sig)
    est, true = (np.concatenate(v) for v in zip(*baseline, strict=True))
    table["paper_plain_median"] = figures(est, true)
    for label in ("uncorrected", "corrected"):
        table[f"{label}_over_paper_plain_median"] = (
            table[label]["mae_cm"] / table["paper_plain_median"]["mae_cm"])
    report = {"range_m": args.range_m, "runs": [r.name for r in args.runs], "trees": table,
              "per_run": per_run}
    text = json.dumps(report, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
