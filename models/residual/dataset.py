"""Training data for the residual model: replay simulated recordings with the correction off and
pair every stem observation with its true tree (truth.csv).

One CSV row per observation: the recording, the truth tree id and tape DBH (cm), the distance (m)
from the observation's centre to the true stem, the uncorrected DBH (cm) and its sigma, and every
feature of StemObservation.features. Observation and truth are compared in the recording's site
frame (the truth's lat/lon projected with the pipeline's SiteFrame).

    python models/residual/dataset.py /tmp/pool/fixed_s101 ... --out /tmp/residual_data
    (one OUT/<name>.csv per recording directory holding recording.mcap and truth.csv)

With ``--synth N --seed S`` it writes OUT/synth_S.csv instead: N single-scan candidates of the
tests' independent ray-casting generator (tests/measure_synth.py: one-sided views, ellipses and
lobed outlines, saplings, mixed pixels), each its own tree.
"""

from __future__ import annotations

import argparse
import csv
import math
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from edge.outputs.evaluate import read_truth
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of
from edge.recording import replay

MATCH_GATE_M = 0.3  # an observation further than this from every true stem is not used


def observations_of(recording: Path, config: EdgeConfig):
    """(observations, site frame) of one replay of ``recording`` with ``config``."""
    pipeline = Pipeline(rig_of(recording), config, site_origin=config.site.origin)
    replay(recording, pipeline, config=config.replay, progress=False)
    pipeline.finish()
    return pipeline.observations, pipeline.site


def cached_observations(run_dir: Path, config: EdgeConfig, cache: Path | None):
    """observations_of(run_dir/recording.mcap), pickled in cache/<run name>.pkl when a cache
    folder is given (card.py re-fuses them without another replay)."""
    path = None if cache is None else cache / f"{run_dir.name}.pkl"
    if path is not None and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    result = observations_of(run_dir / "recording.mcap", config)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.with_suffix(".part").open("wb") as fh:
            pickle.dump(result, fh)
        path.with_suffix(".part").replace(path)
    return result


def rows_of(run_dir: Path, config: EdgeConfig, cache: Path | None = None
            ) -> list[dict[str, float | str]]:
    """One dict per observation that lies within MATCH_GATE_M of exactly one nearest true stem."""
    truth = read_truth(run_dir / "truth.csv")
    obs, site = cached_observations(run_dir, config, cache)
    if site is None or not obs or not truth:
        return []
    e, n, _ = site.to_enu([t.latitude for t in truth], [t.longitude for t in truth],
                          np.full(len(truth), site.origin[2]))
    tree = cKDTree(np.column_stack([e, n]))
    xy = np.array([[o.east_m, o.north_m] for o in obs])
    dist, idx = tree.query(xy, k=min(2, len(truth)))
    dist, idx = np.atleast_2d(dist.T).T, np.atleast_2d(idx.T).T
    rows = []
    for o, d, i in zip(obs, dist, idx, strict=True):
        if d[0] > MATCH_GATE_M or (len(d) > 1 and d[1] < 2 * MATCH_GATE_M):
            continue
        t = truth[int(i[0])]
        row: dict[str, float | str] = {
            "run": run_dir.name, "tree_id": t.tree_id, "true_dbh_cm": t.dbh_cm,
            "match_dist_m": float(d[0]), "dbh_cm": o.dbh_cm, "sigma_dbh_cm": o.sigma_dbh_cm,
            "sigma_random_cm": o.sigma_dbh_random_cm, "t_ns": o.t_ns,
        }
        row.update({k: float(v) for k, v in o.features.items()})
        rows.append(row)
    return rows


def write_rows(path: Path, rows: list[dict[str, float | str]]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r)) if rows else ["run"]
    tmp = path.with_suffix(".part")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("nan" if isinstance(v, float) and math.isnan(v) else v)
                        for k, v in r.items()})
    tmp.replace(path)  # complete files only: a rerun skips what exists


def synth_rows(n: int, seed: int, config: EdgeConfig) -> list[dict[str, float | str]]:
    """Rows of n candidates of tests/measure_synth.py (every kind in turn), seed ``seed``."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    from measure_synth import KINDS, synth_stem

    from edge.measure.stem import measure_stem
    from edge.measure.types import StemObservation

    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        points, truth = synth_stem(rng, KINDS[i % len(KINDS)])
        o = measure_stem(points, config.measure)
        if not isinstance(o, StemObservation):
            continue
        row: dict[str, float | str] = {
            "run": f"synth_{seed}", "tree_id": i, "true_dbh_cm": truth.dbh_cm,
            "match_dist_m": float(np.hypot(*(np.array([o.east_m, o.north_m]) - truth.centre_en))),
            "dbh_cm": o.dbh_cm, "sigma_dbh_cm": o.sigma_dbh_cm,
            "sigma_random_cm": o.sigma_dbh_random_cm, "t_ns": o.t_ns,
        }
        row.update({k: float(v) for k, v in o.features.items()})
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path, help="dirs with recording.mcap and truth.csv")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--synth", type=int, default=0, help="candidates of tests/measure_synth.py")
    ap.add_argument("--seed", type=int, default=0, help="seed of the --synth candidates")
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder for the replays' observations (pickles, for card.py)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    base = EdgeConfig()
    config = replace(base, measure=replace(base.measure, correction_enabled=False))
    if args.synth:
        rows = synth_rows(args.synth, args.seed, config)
        write_rows(args.out / f"synth_{args.seed}.csv", rows)
        print(f"synth seed {args.seed}: {len(rows)} observations", flush=True)
    for run in args.runs:
        dest = args.out / f"{run.name}.csv"
        if dest.exists():
            continue
        rows = rows_of(run, config, args.cache)
        write_rows(dest, rows)
        print(f"{run}: {len(rows)} observations -> {dest}", flush=True)


if __name__ == "__main__":
    main()
