"""THE CALIBRATION TEST: over many ray-cast synthetic stems (circles, ellipses, lobed outlines;
one-sided views at 1-10 m; VLP-16 ring spacing; 3 cm range noise; mixed pixels and beam widening
at the silhouette edges; saplings in front; RTK-float pose bias, heading and extrinsic errors) the
per-observation 95 % intervals must cover the true DBH and the true position (Mahalanobis with the
2x2 covariance <= chi2(2, 0.95) = 5.991) for 93-97 % of the stems. Fixed seed; the figures are
printed (pytest -s) and reproduced by tests/measure_report.py."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_synth import print_summary, run_synthetic_set, summarise

N_STEMS = 900
SEED = 20261213


@pytest.fixture(scope="module")
def table():
    t = summarise(run_synthetic_set(N_STEMS, SEED))
    print_summary(t)
    return t


def test_dbh_intervals_are_calibrated(table):
    assert table["all"]["n"] >= 0.75 * N_STEMS  # most candidates give an observation
    assert 0.93 <= table["all"]["dbh_coverage"] <= 0.97, table["all"]


def test_position_ellipses_are_calibrated(table):
    assert 0.93 <= table["all"]["position_coverage"] <= 0.97, table["all"]


def test_no_group_is_badly_off(table):
    """Robustness: each kind of stem and defect stays within [0.85, 0.995]."""
    for name in ("circle", "ellipse", "lobed", "clutter", "no_clutter"):
        row = table[name]
        assert 0.85 <= row["dbh_coverage"] <= 0.995, (name, row)
        assert 0.85 <= row["position_coverage"] <= 0.995, (name, row)


def test_reconciled_dbh_beats_the_circle_fit(table):
    row = table["all"]
    assert row["mae_cm"] < row["circle_mae_cm"]
    assert abs(row["bias_cm"]) < 1.0
