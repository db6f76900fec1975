"""inventory.csv and inventory.geojson: columns, order, formatting, parse back, validity."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.errors import InputError
from edge.fusion import TreeEstimate
from edge.outputs.geojson import CHI2_95_2DOF, feature_collection, write_geojson
from edge.outputs.inventory import (
    COLUMNS,
    format_inventory,
    iso_ns,
    parse_inventory,
    parse_iso_ns,
    read_inventory,
    rows_from_trees,
    write_inventory,
)

ORIGIN = (61.5, 23.75, 120.0)
CONTRACT_HEADER = (
    "tree_id,latitude,longitude,east_m,north_m,sigma_east_m,sigma_north_m,rho_en,dbh_cm,"
    "sigma_dbh_cm,n_obs,based_on,first_seen,last_seen,units"
)


def _tree(tree_id: int, east: float, north: float, **kw) -> TreeEstimate:
    cov = kw.pop("cov", np.array([[0.0004, 0.0001], [0.0001, 0.0009]]))
    base = dict(
        tree_id=tree_id,
        east_m=east,
        north_m=north,
        cov_en=cov,
        dbh_cm=31.234,
        sigma_dbh_cm=0.61,
        n_obs=50,
        based_on="circle+extreme+lidar",
        first_seen_ns=1_780_000_000_123_456_789,
        last_seen_ns=1_780_000_004_000_000_001,
        units=("unit-a", "unit-b"),
    )
    base.update(kw)
    return TreeEstimate(**base)


def test_header_is_the_contract_and_rows_sorted_with_fixed_formatting():
    rows = rows_from_trees([_tree(7, 10.0, -5.0), _tree(2, 0.0, 0.0)], ORIGIN)
    text = format_inventory(rows)
    lines = text.split("\n")
    assert lines[0] == CONTRACT_HEADER
    assert tuple(lines[0].split(",")) == COLUMNS
    record = next(csv.DictReader(io.StringIO(text)))
    assert record["tree_id"] == "2"
    assert record["latitude"] == "61.50000000" and record["longitude"] == "23.75000000"
    assert record["east_m"] == "0.000"
    assert record["sigma_east_m"] == "0.0200" and record["sigma_north_m"] == "0.0300"
    assert record["rho_en"] == f"{0.0001 / (0.02 * 0.03):.4f}"
    assert record["dbh_cm"] == "31.23" and record["sigma_dbh_cm"] == "0.610"
    assert record["first_seen"] == "2026-05-28T20:26:40.123456789Z"
    assert record["units"] == "unit-a;unit-b"
    assert text.endswith("\n") and "\r" not in text


def test_lat_lon_are_the_site_enu_position():
    (row,) = rows_from_trees([_tree(1, 100.0, 200.0)], ORIGIN)
    e, n, _ = pymap3d.geodetic2enu(row.latitude, row.longitude, ORIGIN[2], *ORIGIN)
    assert e == pytest.approx(100.0, abs=1e-3) and n == pytest.approx(200.0, abs=1e-3)
    assert row.latitude > ORIGIN[0] and row.longitude > ORIGIN[1]


def test_write_read_write_is_byte_identical(tmp_path):
    trees = [_tree(i, 3.0 * i, -1.5 * i, dbh_cm=10 + i * 0.37) for i in range(1, 30)]
    path = tmp_path / "inventory.csv"
    write_inventory(path, rows_from_trees(trees, ORIGIN))
    back = read_inventory(path)
    assert [r.tree_id for r in back] == list(range(1, 30))
    assert back[4].first_seen_ns == 1_780_000_000_123_456_789
    assert back[4].units == ("unit-a", "unit-b")
    assert back[4].cov_en[0, 1] == pytest.approx(0.0001, rel=1e-3)
    again = tmp_path / "again.csv"
    write_inventory(again, back)
    assert again.read_bytes() == path.read_bytes()
    assert not list(tmp_path.glob(".inventory*"))  # no temp file left behind


@settings(max_examples=50, deadline=None)
@given(st.integers(min_value=0, max_value=2**63 - 1))
def test_iso_time_round_trips_nanoseconds(t_ns):
    text = iso_ns(t_ns)
    assert text.endswith("Z")
    assert parse_iso_ns(text) == t_ns


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (
            "1,61.5,23.7,abc,0,0.01,0.01,0,30,1,5,x,2026-05-28T20:26:40Z,2026-05-28T20:26:40Z,u",
            "east_m",
        ),
        ("1,61.5,23.7,0,0,0.01,0.01,0,30,1,5,x,yesterday,2026-05-28T20:26:40Z,u", "first_seen"),
        ("1,61.5,23.7,0,0,0.01", "6 fields"),
        (
            "1,61.5,23.7,0,0,-0.01,0.01,0,30,1,5,x,2026-05-28T20:26:40Z,2026-05-28T20:26:40Z,u",
            "negative",
        ),
    ],
)
def test_malformed_rows_name_the_file_and_line(tmp_path, line, message):
    good = "1,61.5,23.7,0,0,0.01,0.01,0,30,1,5,x,2026-05-28T20:26:40Z,2026-05-28T20:26:40Z,u"
    path = tmp_path / "inv.csv"
    path.write_text(f"{CONTRACT_HEADER}\n{good}\n{line}\n")
    with pytest.raises(InputError, match=r"inv\.csv:3") as info:
        read_inventory(path)
    assert message in str(info.value)


def test_wrong_header_is_an_error():
    with pytest.raises(InputError, match="header"):
        parse_inventory("tree_id,lat,lon\n1,2,3\n", "x.csv")
    with pytest.raises(InputError, match="empty"):
        parse_inventory("", "x.csv")


def _signed_area(ring):
    ring = np.asarray(ring)
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def test_geojson_is_rfc7946_points_and_ccw_ellipses(tmp_path):
    trees = [_tree(1, 5.0, 5.0), _tree(2, -20.0, 40.0, cov=np.diag([0.01, 0.0025]))]
    rows = rows_from_trees(trees, ORIGIN)
    path = tmp_path / "inventory.geojson"
    write_geojson(path, rows, ORIGIN)
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection" and "crs" not in doc
    points = [f for f in doc["features"] if f["properties"]["kind"] == "tree"]
    ellipses = [f for f in doc["features"] if f["properties"]["kind"] == "ellipse95"]
    assert len(points) == 2 and len(ellipses) == 2
    for feature, row in zip(points, rows, strict=True):
        assert feature["type"] == "Feature"
        assert feature["geometry"]["type"] == "Point"
        lon, lat = feature["geometry"]["coordinates"]
        assert lon == pytest.approx(row.longitude, abs=1e-8)
        assert lat == pytest.approx(row.latitude, abs=1e-8)
        props = feature["properties"]
        for key in (
            "tree_id",
            "dbh_cm",
            "sigma_dbh_cm",
            "sigma_east_m",
            "sigma_north_m",
            "rho_en",
            "n_obs",
            "based_on",
        ):
            assert key in props
        assert props["dbh_cm"] == 31.23 and props["tree_id"] == row.tree_id
    for feature, row in zip(ellipses, rows, strict=True):
        (ring,) = feature["geometry"]["coordinates"]
        assert feature["geometry"]["type"] == "Polygon"
        assert len(ring) >= 4 and ring[0] == ring[-1]
        assert _signed_area(ring) > 0  # counter-clockwise exterior ring
        lon, lat = np.array(ring).T
        e, n, _ = pymap3d.geodetic2enu(lat, lon, np.full_like(lat, ORIGIN[2]), *ORIGIN)
        d = np.stack([e - row.east_m, n - row.north_m], axis=1)
        m2 = np.einsum("ki,ij,kj->k", d, np.linalg.inv(row.cov_en), d)
        assert m2 == pytest.approx(np.full(len(ring), CHI2_95_2DOF), rel=0.02)
    assert feature_collection(rows, ORIGIN, ellipses=False)["features"] == points
