"""Evaluation of an inventory against a truth.csv (``edge evaluate``).

Association: inventory trees and truth trees are matched one-to-one by horizontal distance within
``gate_m`` (default 0.5 m; :func:`edge.outputs.matching.match_points`, a global assignment).
Positions are compared through their latitude/longitude, projected (pymap3d) onto one tangent
plane at the first truth tree: an inventory's site origin (by default its first GNSS fix) need not
be the truth's, so their east_m/north_m are not comparable; lat/lon always are. Errors are taken as
east/north differences on that plane (the rotation between two tangent planes a few km apart is
far below the sigmas).

- range: with ``range_m`` set, recall is over truth trees with min_path_dist_m <= range_m, and
  precision over reported trees within range: a matched tree takes its truth tree's
  min_path_dist_m, an unmatched one that of the nearest truth tree (the inventory does not carry
  the path; the nearest tree is a close proxy in a forest). Error figures use the matched pairs
  whose truth tree is within range.
- recall = matched truth / truth; precision = matched reported / reported.
- DBH (cm): MAE, RMSE, bias (mean of estimate - truth), R2 = 1 - SS_res / SS_tot over the truth.
- position_rmse_m: sqrt(mean(de^2 + dn^2)).
- coverage of the 95 % intervals: DBH |error| <= 1.96 sigma; position: squared Mahalanobis distance
  under the reported covariance <= 5.991 (chi-square 2 dof, 0.95).
- duplicates: unmatched reported trees within ``gate_m`` of a matched truth tree (a tree reported
  twice); duplicate_rate = duplicates / matched.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pymap3d
from scipy.spatial import cKDTree

from edge.errors import InputError
from edge.outputs.geojson import CHI2_95_2DOF
from edge.outputs.inventory import InventoryRow
from edge.outputs.matching import match_points

TRUTH_COLUMNS = (
    "tree_id",
    "latitude",
    "longitude",
    "east_m",
    "north_m",
    "dbh_cm",
    "min_path_dist_m",
)
DEFAULT_GATE_M = 0.5
Z95 = 1.959963984540054


@dataclass(frozen=True)
class TruthRow:
    """One true tree of truth.csv: site ENU metres, WGS84 degrees, tape DBH in cm, and the
    closest distance (m) of the vehicle's path to it."""

    tree_id: str
    latitude: float
    longitude: float
    east_m: float
    north_m: float
    dbh_cm: float
    min_path_dist_m: float


def parse_truth(text: str, source: str = "truth.csv") -> list[TruthRow]:
    """Rows of a truth CSV text; InputError naming ``source`` and the line on bad input."""
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise InputError(f"{source}:1: empty file, expected the header {','.join(TRUTH_COLUMNS)}")
    header = [h.strip() for h in header]
    missing = [c for c in TRUTH_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{source}:1: header lacks {', '.join(missing)} (truth.csv columns: "
            f"{','.join(TRUTH_COLUMNS)})"
        )
    index = {c: header.index(c) for c in TRUTH_COLUMNS}
    rows: list[TruthRow] = []
    for fields in reader:
        where = f"{source}:{reader.line_num}"
        if not fields or all(not f.strip() for f in fields):
            continue
        if len(fields) != len(header):
            raise InputError(f"{where}: {len(fields)} fields, expected {len(header)}")
        values: dict[str, float] = {}
        for column in TRUTH_COLUMNS[1:]:
            text_value = fields[index[column]].strip()
            try:
                values[column] = float(text_value)
            except ValueError:
                raise InputError(
                    f"{where}: column '{column}': {text_value!r} is not a number"
                ) from None
            if not math.isfinite(values[column]):
                raise InputError(f"{where}: column '{column}': {text_value!r} is not finite")
        rows.append(TruthRow(tree_id=fields[index["tree_id"]].strip(), **values))
    return rows


def read_truth(path: str | Path) -> list[TruthRow]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the truth ({exc})") from exc
    return parse_truth(text, str(path))


@dataclass(frozen=True)
class Evaluation:
    """Figures of one inventory against its truth (nan where undefined, e.g. no matches)."""

    range_m: float | None
    gate_m: float
    n_truth: int
    n_reported: int
    n_matched: int
    recall: float
    precision: float
    dbh_mae_cm: float
    dbh_rmse_cm: float
    dbh_bias_cm: float
    dbh_r2: float
    position_rmse_m: float
    dbh_coverage_95: float
    position_coverage_95: float
    duplicates: int
    duplicate_rate: float

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready: nan becomes None (null)."""
        out: dict[str, float | int | None] = {}
        for key, value in asdict(self).items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None
            else:
                out[key] = value
        return out


def common_plane(
    inv: Sequence[InventoryRow], truth: Sequence[TruthRow]
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) east/north (m) of the inventory and of the truth on the tangent plane at the first
    truth tree (or the first inventory tree when there is no truth), from their lat/lon."""
    anchor = truth[0] if truth else (inv[0] if inv else None)
    if anchor is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lat0, lon0 = anchor.latitude, anchor.longitude

    def plane(rows: Sequence[InventoryRow] | Sequence[TruthRow]) -> np.ndarray:
        if not rows:
            return np.zeros((0, 2))
        lat = np.array([r.latitude for r in rows])
        lon = np.array([r.longitude for r in rows])
        e, n, _ = pymap3d.geodetic2enu(lat, lon, np.zeros_like(lat), lat0, lon0, 0.0)
        return np.stack([np.atleast_1d(e), np.atleast_1d(n)], axis=1)

    return plane(inv), plane(truth)


def _ratio(a: int, b: int) -> float:
    return a / b if b else math.nan


def evaluate(
    inventory: Sequence[InventoryRow],
    truth: Sequence[TruthRow],
    *,
    range_m: float | None = None,
    gate_m: float = DEFAULT_GATE_M,
) -> Evaluation:
    """Recall, precision, DBH and position errors, coverage and duplicates (module docstring)."""
    inv = sorted(inventory, key=lambda r: r.tree_id)
    truth = list(truth)
    p_inv, p_truth = common_plane(inv, truth)
    path_dist = np.array([t.min_path_dist_m for t in truth])
    limit = math.inf if range_m is None else range_m
    pairs = match_points(p_inv, p_truth, gate_m)
    inv_of_truth = {j: i for i, j in pairs}
    truth_of_inv = {i: j for i, j in pairs}
    # each reported tree's path distance: its match's, else its nearest truth tree's
    if len(truth) and len(inv):
        _, nearest = cKDTree(p_truth).query(p_inv)
        inv_dist = np.array(
            [path_dist[truth_of_inv.get(i, int(nearest[i]))] for i in range(len(inv))]
        )
    else:
        inv_dist = np.full(len(inv), math.inf if len(truth) == 0 else 0.0)
    truth_in = path_dist <= limit
    inv_in = inv_dist <= limit
    in_pairs = [(i, j) for i, j in pairs if truth_in[j]]
    n_truth = int(truth_in.sum())
    n_reported = int(inv_in.sum())
    recall = _ratio(len(in_pairs), n_truth)
    precision = _ratio(sum(1 for i, _ in pairs if inv_in[i]), n_reported)

    est = np.array([inv[i].dbh_cm for i, _ in in_pairs])
    true = np.array([truth[j].dbh_cm for _, j in in_pairs])
    sig = np.array([inv[i].sigma_dbh_cm for i, _ in in_pairs])
    err = est - true
    d_en = np.array([p_inv[i] - p_truth[j] for i, j in in_pairs]).reshape(-1, 2)
    m2 = np.array(
        [
            float(d @ np.linalg.solve(inv[i].cov_en + np.eye(2) * 1e-12, d))
            for (i, _), d in zip(in_pairs, d_en, strict=True)
        ]
    )
    n = len(in_pairs)
    ss_tot = float(np.sum((true - true.mean()) ** 2)) if n else math.nan
    r2 = 1.0 - float(np.sum(err**2)) / ss_tot if n and ss_tot > 0 else math.nan

    # duplicates: unmatched reported trees within the gate of a matched truth tree
    duplicates = 0
    unmatched = [i for i in range(len(inv)) if i not in truth_of_inv and inv_in[i]]
    if unmatched and pairs:
        matched_truth = np.array(sorted(inv_of_truth))
        tree = cKDTree(p_truth[matched_truth])
        dist, _ = tree.query(p_inv[unmatched])
        duplicates = int(np.sum(dist <= gate_m))
    return Evaluation(
        range_m=range_m,
        gate_m=gate_m,
        n_truth=n_truth,
        n_reported=n_reported,
        n_matched=n,
        recall=recall,
        precision=precision,
        dbh_mae_cm=float(np.mean(np.abs(err))) if n else math.nan,
        dbh_rmse_cm=float(np.sqrt(np.mean(err**2))) if n else math.nan,
        dbh_bias_cm=float(np.mean(err)) if n else math.nan,
        dbh_r2=r2,
        position_rmse_m=float(np.sqrt(np.mean(np.sum(d_en**2, axis=1)))) if n else math.nan,
        dbh_coverage_95=float(np.mean(np.abs(err) <= Z95 * sig)) if n else math.nan,
        position_coverage_95=float(np.mean(m2 <= CHI2_95_2DOF)) if n else math.nan,
        duplicates=duplicates,
        duplicate_rate=_ratio(duplicates, n),
    )
