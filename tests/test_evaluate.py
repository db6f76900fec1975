"""Evaluation against truth.csv and the ``edge evaluate`` command, on hand-built pairs whose
answers are worked out here."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from edge.cli import evaluate as evaluate_cli
from edge.errors import InputError
from edge.fusion import TreeEstimate
from edge.outputs.evaluate import evaluate, parse_truth, read_truth
from edge.outputs.inventory import rows_from_trees, write_inventory

REPO = Path(__file__).resolve().parents[1]
ORIGIN = (61.5, 23.75, 120.0)
TRUTH_ENU = [  # id, east, north, dbh, min_path_dist
    ("T1", 0.0, 0.0, 20.0, 1.0),
    ("T2", 5.0, 0.0, 30.0, 2.0),
    ("T3", 10.0, 0.0, 40.0, 3.0),
    ("T4", 15.0, 0.0, 25.0, 4.0),
    ("T5", 20.0, 0.0, 35.0, 9.0),
]


def _truth_csv(origin=ORIGIN, shift_en=(0.0, 0.0)) -> str:
    """truth.csv with lat/lon of the ENU positions at ``origin``; east/north written relative to
    a site origin moved by ``shift_en`` (another site frame, same places)."""
    lines = ["tree_id,latitude,longitude,east_m,north_m,dbh_cm,min_path_dist_m"]
    for tid, e, n, d, p in TRUTH_ENU:
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, *origin)
        lines.append(
            f"{tid},{lat:.9f},{lon:.9f},{e - shift_en[0]:.4f},{n - shift_en[1]:.4f},{d},{p}"
        )
    return "\n".join(lines) + "\n"


TRUTH = _truth_csv()
#            id  east   north  dbh   sigma_dbh  (sigma position 0.02 m, rho 0)
INVENTORY = [
    (1, 0.03, 0.04, 21.0, 0.6),  # T1: 5 cm off (m2 = 6.25, outside), dbh +1 (inside 1.176)
    (2, 5.0, 0.0, 29.0, 0.4),  # T2: exact position, dbh -1 (outside 0.784)
    (3, 10.1, 0.0, 40.5, 1.0),  # T3: 10 cm off (outside), dbh +0.5 (inside)
    (4, 5.2, 0.0, 30.0, 1.0),  # a second report of T2: duplicate
    (5, 50.0, 50.0, 30.0, 1.0),  # nothing there; nearest truth T5 (path 9 m)
    (6, 20.0, 0.05, 36.0, 1.0),  # T5: 5 cm off (outside), dbh +1 (inside)
]  # T4 is missed


def _rows():
    trees = [
        TreeEstimate(i, e, n, np.diag([0.0004, 0.0004]), d, s, 30, "circle", 0, 10**9, ("u",))
        for i, e, n, d, s in INVENTORY
    ]
    return rows_from_trees(trees, ORIGIN)


def test_evaluation_without_range():
    result = evaluate(_rows(), parse_truth(TRUTH))
    err = np.array([1.0, -1.0, 0.5, 1.0])
    true = np.array([20.0, 30.0, 40.0, 35.0])
    assert (result.n_truth, result.n_reported, result.n_matched) == (5, 6, 4)
    assert result.recall == pytest.approx(4 / 5)
    assert result.precision == pytest.approx(4 / 6)
    assert result.dbh_mae_cm == pytest.approx(np.mean(np.abs(err)))
    assert result.dbh_rmse_cm == pytest.approx(math.sqrt(np.mean(err**2)))
    assert result.dbh_bias_cm == pytest.approx(0.375)
    r2 = 1 - np.sum(err**2) / np.sum((true - true.mean()) ** 2)
    assert result.dbh_r2 == pytest.approx(r2)
    pos_sq = np.array([0.03**2 + 0.04**2, 0.0, 0.1**2, 0.05**2])
    assert result.position_rmse_m == pytest.approx(math.sqrt(pos_sq.mean()), abs=1e-6)
    assert result.dbh_coverage_95 == pytest.approx(3 / 4)
    assert result.position_coverage_95 == pytest.approx(1 / 4)
    assert result.duplicates == 1 and result.duplicate_rate == pytest.approx(1 / 4)


def test_evaluation_within_range():
    result = evaluate(_rows(), parse_truth(TRUTH), range_m=6.0)
    # truth within 6 m of the path: T1..T4; reported within range: 1, 2, 3 and duplicate 4
    assert (result.n_truth, result.n_reported, result.n_matched) == (4, 4, 3)
    assert result.recall == pytest.approx(3 / 4)
    assert result.precision == pytest.approx(3 / 4)
    assert result.dbh_mae_cm == pytest.approx((1.0 + 1.0 + 0.5) / 3)
    assert result.dbh_coverage_95 == pytest.approx(2 / 3)


def test_truth_in_another_site_frame_is_matched_through_lat_lon():
    shifted = parse_truth(_truth_csv(shift_en=(120.0, -40.0)))
    assert evaluate(_rows(), shifted).to_dict() == evaluate(_rows(), parse_truth(TRUTH)).to_dict()


def test_gate_limits_the_matches():
    result = evaluate(_rows(), parse_truth(TRUTH), gate_m=0.06)
    assert result.n_matched == 3  # tree 3 is 10 cm from T3
    assert result.recall == pytest.approx(3 / 5)


def test_no_match_gives_nulls_not_nan():
    result = evaluate(_rows()[4:5], parse_truth(TRUTH)).to_dict()
    assert result["recall"] == 0.0 and result["dbh_mae_cm"] is None
    json.dumps(result, allow_nan=False)


def _args(inventory, truth, **kw):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    evaluate_cli.register(sub)
    extra = [x for k, v in kw.items() for x in (f"--{k}", str(v))]
    return parser.parse_args(["evaluate", str(inventory), str(truth), *extra])


def test_cli_prints_one_json_object(tmp_path, capsys):
    inventory = tmp_path / "inventory.csv"
    truth = tmp_path / "truth.csv"
    write_inventory(inventory, _rows())
    truth.write_text(TRUTH)
    args = _args(inventory, truth, range=6)
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["recall"] == pytest.approx(0.75) and out["precision"] == pytest.approx(0.75)
    for key in (
        "dbh_mae_cm",
        "dbh_rmse_cm",
        "dbh_bias_cm",
        "dbh_r2",
        "position_rmse_m",
        "dbh_coverage_95",
        "position_coverage_95",
    ):
        assert key in out


def test_cli_malformed_csv_names_file_and_line(tmp_path):
    inventory = tmp_path / "inventory.csv"
    write_inventory(inventory, _rows())
    truth = tmp_path / "truth.csv"
    truth.write_text(TRUTH.replace("10.0000,0.0000,40.0", "10.0000,zero,40.0"))
    with pytest.raises(InputError, match=r"truth\.csv:4: column 'north_m'"):
        args = _args(inventory, truth)
        args.func(args)
    with pytest.raises(InputError, match=r"t2\.csv:1: header lacks dbh_cm"):
        read_truth(_write(tmp_path / "t2.csv", "tree_id,latitude,longitude,east_m,north_m\n"))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_console_script_exit_status_2_on_bad_input(tmp_path):
    inventory = tmp_path / "inventory.csv"
    inventory.write_text("tree_id,lat\n1,2\n")
    truth = _write(tmp_path / "truth.csv", TRUTH)
    proc = subprocess.run(
        [sys.executable, "-m", "edge.cli.main", "evaluate", str(inventory), str(truth)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert proc.returncode == 2
    assert "inventory.csv:1" in proc.stderr
