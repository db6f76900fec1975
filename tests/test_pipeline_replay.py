"""The whole pipeline over a simulated recording: outputs, determinism, --expect regressions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edge.cli.main import main
from edge.outputs.inventory import format_inventory, read_inventory
from edge.pipeline.config import parse_config
from edge.sim.run import SimConfig, simulate


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    return simulate(out, SimConfig(seed=2, seconds=15.0, camera=False)).recording


def test_replay_writes_the_outputs_deterministically(recording, tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["replay", str(recording), "--out", str(a), "--unit", "unit-7"]) == 0
    assert main(["replay", str(recording), "--out", str(b), "--unit", "unit-7"]) == 0
    inventory = (a / "inventory.csv").read_bytes()
    assert inventory == (b / "inventory.csv").read_bytes()
    rows = read_inventory(a / "inventory.csv")
    assert rows and all(r.units == ("unit-7",) for r in rows)
    assert all(r.sigma_dbh_cm > 0 and r.sigma_east_m > 0 for r in rows)
    geo = json.loads((a / "inventory.geojson").read_text())
    points = [f for f in geo["features"] if f["geometry"]["type"] == "Point"]
    assert len(points) == len(rows)
    report = json.loads((a / "report.json").read_text())
    assert report["counts"]["trees_confirmed"] == len(rows)
    assert report["pipeline"]["gnss"]["fixes"] > 100
    assert "lidar" in report["uncertainty_budget"]["observation_dbh_sigma_cm_rms"]
    # the simulated VLP-16 is as noisy as its rig.toml says: the fits' residuals tell so
    noise = report["lidar_noise_check"]
    assert noise["readings"] > 0 and not noise["quieter_than_stated"]
    effective = parse_config((a / "config.toml").read_text())
    assert effective.fusion.unit_id == "unit-7"


def test_expect_passes_the_same_inventory_and_fails_a_regression(recording, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["replay", str(recording), "--out", str(out)]) == 0
    accepted = tmp_path / "accepted.csv"
    accepted.write_bytes((out / "inventory.csv").read_bytes())
    assert main(["replay", str(recording), "--out", str(out), "--expect", str(accepted)]) == 0
    rows = read_inventory(accepted)
    tampered = [rows[0].__class__(**{**rows[0].__dict__, "dbh_cm": rows[0].dbh_cm + 5.0})]
    accepted.write_text(format_inventory(tampered + rows[1:]))
    capsys.readouterr()
    assert main(["replay", str(recording), "--out", str(out), "--expect", str(accepted)]) == 1
    assert str(rows[0].tree_id) in capsys.readouterr().err


def test_camera_on_without_camera_images_is_a_clear_error(recording, tmp_path, capsys):
    assert main(["replay", str(recording), "--out", str(tmp_path), "--camera", "on"]) == 2
    err = capsys.readouterr().err
    assert "no camera images" in err and "--camera off" in err


def test_report_draws_a_png_with_truth(recording, tmp_path) -> None:
    from PIL import Image

    out = tmp_path / "run"
    assert main(["replay", str(recording), "--out", str(out)]) == 0
    truth = recording.parent / "truth.csv"
    assert main(["report", str(out), "--truth", str(truth)]) == 0
    with Image.open(out / "report.png") as png:
        assert png.format == "PNG" and png.width > 1000
    assert main(["report", str(tmp_path / "nowhere")]) == 2
