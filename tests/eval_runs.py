"""Multi-run evaluation of the tree map: replay recordings, fuse, score against their truth.

Usage (from the repository root, in the venv)::

    nice -n 10 python tests/eval_runs.py /tmp/pool/fixed_s101 /tmp/pool/float_s121 ... \
        [--range 6] [--cache /tmp/fusion_cache] [--json OUT.json] [--set key=value ...]

Each argument is a folder with recording.mcap and truth.csv (what ``edge simulate`` writes). The
recording goes through the whole pipeline (:class:`edge.pipeline.pipeline.Pipeline`) once; its
stem observations (grouped into the pipeline's batches by their scan time) and site origin are
cached under ``--cache`` (with the GNSS-bias covariance and the antenna position of each batch) so
that later runs re-fuse them without replaying (``--fresh`` replays
again, e.g. after a change in measurement). The fusion is then run on the cached batches with the
default :class:`edge.fusion.FusionConfig` changed by ``--set`` (e.g. ``--set merge_probability=
0.9999``), and the inventory is scored by :func:`edge.outputs.evaluate.evaluate` (``edge
evaluate``'s figures): recall, precision, DBH MAE / bias, position RMSE, 95 % coverage of DBH and
position, and trees reported twice.

Not a test (pytest collects ``test_*.py`` only): a measuring tool that prints one row per run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from edge.fusion import FusionConfig, TreeMap
from edge.measure.types import StemObservation
from edge.outputs.evaluate import Evaluation, evaluate, read_truth
from edge.outputs.inventory import rows_from_trees
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of
from edge.recording import replay

COLUMNS = (
    ("recall", "recall", "{:.3f}"),
    ("prec", "precision", "{:.3f}"),
    ("mae", "dbh_mae_cm", "{:.2f}"),
    ("bias", "dbh_bias_cm", "{:+.2f}"),
    ("rmse_pos", "position_rmse_m", "{:.3f}"),
    ("cov_dbh", "dbh_coverage_95", "{:.2f}"),
    ("cov_pos", "position_coverage_95", "{:.2f}"),
    ("dups", "duplicates", "{:d}"),
    ("n", "n_matched", "{:d}"),
    ("rep", "n_reported", "{:d}"),
)


@dataclasses.dataclass
class Observed:
    """What one replay gave fusion: its batches (one per pipeline window, each with the GNSS-bias
    covariance the pipeline passed along, or None) and the site origin."""

    batches: list[list[StemObservation]]
    origin: tuple[float, float, float]
    gnss_bias: list[np.ndarray | None] = dataclasses.field(default_factory=list)
    antenna: list[np.ndarray | None] = dataclasses.field(default_factory=list)


def observe(run_dir: Path, config: EdgeConfig) -> Observed:
    """Replay ``run_dir/recording.mcap`` through the pipeline and keep what it fused, batch by
    batch (the tree map's update is wrapped on this one pipeline to record its arguments)."""
    recording = run_dir / "recording.mcap"
    pipeline = Pipeline(rig_of(recording), config, site_origin=config.site.origin)
    batches: list[list[StemObservation]] = []
    bias: list[np.ndarray | None] = []
    antenna: list[np.ndarray | None] = []
    real_update = pipeline.tree_map.update

    def recording_update(observations, gnss_bias_cov_en=None, antenna_en=None):
        if observations:
            batches.append(list(observations))
            bias.append(None if gnss_bias_cov_en is None else np.array(gnss_bias_cov_en))
            antenna.append(None if antenna_en is None else np.array(antenna_en))
        return real_update(observations, gnss_bias_cov_en, antenna_en)

    pipeline.tree_map.update = recording_update
    replay(recording, pipeline, config=config.replay, progress=False)
    pipeline.finish()
    if pipeline.site is None:
        raise SystemExit(f"{recording}: no GNSS fix")
    return Observed(batches, tuple(pipeline.site.origin), bias, antenna)


def cached_observe(run_dir: Path, cache: Path | None, fresh: bool) -> Observed:
    """:func:`observe` through a pickle cache keyed by the run folder's name."""
    path = None if cache is None else cache / f"{run_dir.name}.pkl"
    if path is not None and path.exists() and not fresh:
        with path.open("rb") as f:
            return pickle.load(f)
    observed = observe(run_dir, EdgeConfig())
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:
            pickle.dump(observed, f)
    return observed


def fuse(observed: Observed, config: FusionConfig, no_drift: bool = False) -> TreeMap:
    """The batches through a fresh tree map (``no_drift``: without the GNSS-bias covariances)."""
    treemap = TreeMap(config)
    bias = getattr(observed, "gnss_bias", None) or [None] * len(observed.batches)
    antenna = getattr(observed, "antenna", None) or [None] * len(observed.batches)
    for batch, cov, at in zip(observed.batches, bias, antenna, strict=True):
        treemap.update(batch, None if no_drift else cov, at)
    return treemap


def score(run_dir: Path, treemap: TreeMap, origin, range_m: float) -> Evaluation:
    rows = rows_from_trees(treemap.trees(), origin)
    return evaluate(rows, read_truth(run_dir / "truth.csv"), range_m=range_m)


def pool(runs: list[dict]) -> dict[str, float | int]:
    """The runs' figures pooled over their trees: rates weighted by the trees each is over,
    RMSEs through their mean squares, counts summed."""
    def wmean(key: str, weight: str, square: bool = False) -> float:
        pairs = [(r[key], r[weight]) for r in runs if r[key] is not None and r[weight]]
        total = sum(w for _, w in pairs)
        if not total:
            return math.nan
        if square:
            return math.sqrt(sum(v * v * w for v, w in pairs) / total)
        return sum(v * w for v, w in pairs) / total

    out: dict[str, float | int] = {
        key: sum(int(r[key]) for r in runs)
        for key in ("n_truth", "n_reported", "n_matched", "duplicates")
    }
    out["recall"] = wmean("recall", "n_truth")
    out["precision"] = wmean("precision", "n_reported")
    for key in ("dbh_mae_cm", "dbh_bias_cm", "dbh_coverage_95", "position_coverage_95"):
        out[key] = wmean(key, "n_matched")
    for key in ("dbh_rmse_cm", "position_rmse_m"):
        out[key] = wmean(key, "n_matched", square=True)
    return out


def parse_sets(items: list[str]) -> dict[str, object]:
    """``key=value`` pairs for FusionConfig, values typed after the field's default."""
    defaults = FusionConfig()
    out: dict[str, object] = {}
    for item in items:
        key, _, value = item.partition("=")
        if not hasattr(defaults, key):
            raise SystemExit(f"--set {item}: FusionConfig has no field {key!r}")
        kind = type(getattr(defaults, key))
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--set {item}: {key} takes true or false")
            out[key] = value.lower() in ("true", "1")
        else:
            out[key] = value if kind is str else kind(float(value)) if kind is int else kind(value)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="folders with recording.mcap, truth.csv")
    parser.add_argument("--range", dest="range_m", type=float, default=6.0)
    parser.add_argument("--cache", type=Path, default=None, help="folder for cached observations")
    parser.add_argument("--fresh", action="store_true", help="replay even when cached")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--no-drift", action="store_true",
                        help="fuse without the GNSS-bias covariances (the full floor)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    config = dataclasses.replace(FusionConfig(), **parse_sets(args.sets))
    header = f"{'run':<14}" + "".join(f"{name:>9}" for name, _, _ in COLUMNS)
    print(header)
    results: dict[str, dict] = {}
    for run_dir in args.runs:
        start = time.perf_counter()
        observed = cached_observe(run_dir, args.cache, args.fresh)
        treemap = fuse(observed, config, args.no_drift)
        ev = score(run_dir, treemap, observed.origin, args.range_m)
        figures = ev.to_dict()
        figures["seconds"] = time.perf_counter() - start
        figures["gnss_bias_tau_s"] = treemap.gnss_bias_tau_s()
        results[run_dir.name] = figures
        cells = []
        for _, key, fmt in COLUMNS:
            value = getattr(ev, key)
            cells.append(f"{'nan':>9}" if isinstance(value, float) and math.isnan(value)
                         else f"{fmt.format(value):>9}")
        print(f"{run_dir.name:<14}" + "".join(cells), flush=True)
    if len(results) > 1:
        pooled = pool(list(results.values()))
        results["pooled"] = pooled
        print(f"{'pooled':<14}" + "".join(
            f"{fmt.format(pooled[key]):>9}" for _, key, fmt in COLUMNS), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
