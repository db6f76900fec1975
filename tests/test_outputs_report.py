"""report.json: counts, rejections by reason, the uncertainty budget, the filter comparison."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.synthetic import T0_NS, observation
from edge.measure.types import Rejection
from edge.outputs.report import ReportBuilder, write_report


def test_report_counts_budget_and_filters(tmp_path):
    treemap = TreeMap(FusionConfig())
    builder = ReportBuilder()
    dbh = [30.0, 31.0, 29.0, 30.5]
    for k, d in enumerate(dbh):
        obs = dataclasses.replace(
            observation(T0_NS + k * 10**8, 1.0, 2.0, d),
            budget={"lidar": 0.3, "fit": 0.4 * (k + 1)},
            position_budget={"pose": 0.01},
        )
        builder.add_observations([obs])
        treemap.update([obs])
    for k, d in enumerate([30.0, 34.0, 26.0, 33.0, 27.0]):  # readings 1 cm sigma apart by 3
        treemap.update([observation(T0_NS + k * 10**8, 5.0, 2.0, d)])
    treemap.update([observation(T0_NS + 10**9, 9.0, 9.0, 20.0)])  # one tentative
    builder.add_rejections(
        [
            Rejection("arc_coverage"),
            Rejection("too_few_points"),
            Rejection("arc_coverage", "12 deg"),
        ]
    )
    builder.add_timing("fusion", 0.25)
    builder.add_timing("fusion", 0.5)
    report = builder.build(treemap, truth_dbh_cm={1: 30.0}, extra={"unit": "u1"})
    counts = report["counts"]
    assert counts["observations"] == 4 and counts["observations_by_source"] == {"lidar": 4}
    assert counts["trees_confirmed"] == 2 and counts["tracks_tentative"] == 1
    assert counts["rejections"] == 3
    assert report["rejections"] == {"arc_coverage": 2, "too_few_points": 1}
    budget = report["uncertainty_budget"]
    fit = [0.4, 0.8, 1.2, 1.6]
    assert budget["observation_dbh_sigma_cm_rms"]["fit"] == pytest.approx(
        np.sqrt(np.mean(np.square(fit)))
    )
    assert budget["observation_dbh_sigma_cm_rms"]["lidar"] == pytest.approx(0.3)
    assert budget["observation_dbh_systematic_cm_rms"] == pytest.approx(0.5)
    assert budget["tree_dbh_sigma_cm_rms"] > 0.5  # the systematic floor stays
    assert budget["trees_dbh_floor_from_scatter"] == 1  # the second tree's, not the first's
    # two trees of under 10 readings do not tell the ovality prior: the model's stands
    assert budget["ovality_prior"] == {"along_view": 0.0, "along_view_sigma": 0.0, "scale": 1.0}
    assert report["timings_s"]["fusion"] == {"total": 0.75, "calls": 2}
    figures = report["temporal_filters"]["figures"]
    assert figures["median"]["mae_cm"] == pytest.approx(abs(np.median(dbh) - 30.0))
    assert figures["mean"]["bias_cm"] == pytest.approx(np.mean(dbh) - 30.0)
    assert report["unit"] == "u1"
    path = tmp_path / "report.json"
    write_report(path, report)
    assert json.loads(path.read_text()) == json.loads(json.dumps(report))


def test_empty_report_is_strict_json(tmp_path):
    report = ReportBuilder().build(TreeMap())
    assert report["counts"]["trees_confirmed"] == 0
    write_report(tmp_path / "r.json", report)
    json.loads((tmp_path / "r.json").read_text())
