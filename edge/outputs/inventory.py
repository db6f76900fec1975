"""inventory.csv (and consensus.csv): writing, reading, geodesy.

Columns, in this order (CONTRACT): tree_id, latitude, longitude, east_m, north_m, sigma_east_m,
sigma_north_m, rho_en, dbh_cm, sigma_dbh_cm, n_obs, based_on, first_seen, last_seen, units.
Latitude/longitude: WGS84 degrees of the site-ENU position via pymap3d (the stem centre at breast
height; the height above the tangent plane is taken as 0, which moves lat/lon by far less than a
millimetre). first_seen/last_seen: ISO 8601 UTC with nanoseconds. units: ids joined by ';'.

The formatting is fixed so identical trees give identical bytes: 8 decimals for lat/lon (about
1 mm), 3 for metres (mm), 4 for position sigmas and rho_en, 2 for dbh_cm, 3 for sigma_dbh_cm;
rows sorted by tree_id; '\\n' line ends; a file is written atomically (temp file + rename).
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pymap3d

from edge.errors import InputError
from edge.fusion.estimate import TreeEstimate

COLUMNS = (
    "tree_id",
    "latitude",
    "longitude",
    "east_m",
    "north_m",
    "sigma_east_m",
    "sigma_north_m",
    "rho_en",
    "dbh_cm",
    "sigma_dbh_cm",
    "n_obs",
    "based_on",
    "first_seen",
    "last_seen",
    "units",
)

#: (latitude deg, longitude deg, ellipsoidal height m) of the site ENU origin
Origin = tuple[float, float, float]


@dataclass(frozen=True)
class InventoryRow:
    """One row of inventory.csv: site ENU metres, WGS84 degrees, cm, int64 ns UTC."""

    tree_id: int
    latitude: float
    longitude: float
    east_m: float
    north_m: float
    sigma_east_m: float
    sigma_north_m: float
    rho_en: float
    dbh_cm: float
    sigma_dbh_cm: float
    n_obs: int
    based_on: str
    first_seen_ns: int
    last_seen_ns: int
    units: tuple[str, ...]

    @property
    def cov_en(self) -> np.ndarray:
        """(2, 2) horizontal covariance (m^2) from the sigmas and rho_en."""
        se, sn, rho = self.sigma_east_m, self.sigma_north_m, self.rho_en
        return np.array([[se * se, rho * se * sn], [rho * se * sn, sn * sn]])


def rows_from_trees(trees: Sequence[TreeEstimate], origin: Origin) -> list[InventoryRow]:
    """Inventory rows of the fused trees, sorted by tree_id, geo-referenced at ``origin``."""
    ordered = sorted(trees, key=lambda t: t.tree_id)
    if not ordered:
        return []
    east = np.array([t.east_m for t in ordered])
    north = np.array([t.north_m for t in ordered])
    lat, lon, _ = pymap3d.enu2geodetic(east, north, np.zeros_like(east), *origin)
    lat = np.atleast_1d(lat)
    lon = np.atleast_1d(lon)
    return [
        InventoryRow(
            tree_id=t.tree_id,
            latitude=float(lat[k]),
            longitude=float(lon[k]),
            east_m=t.east_m,
            north_m=t.north_m,
            sigma_east_m=t.sigma_east_m,
            sigma_north_m=t.sigma_north_m,
            rho_en=t.rho_en,
            dbh_cm=t.dbh_cm,
            sigma_dbh_cm=t.sigma_dbh_cm,
            n_obs=t.n_obs,
            based_on=t.based_on,
            first_seen_ns=t.first_seen_ns,
            last_seen_ns=t.last_seen_ns,
            units=tuple(t.units),
        )
        for k, t in enumerate(ordered)
    ]


def iso_ns(t_ns: int) -> str:
    """int64 ns UTC as ISO 8601 with nanoseconds, e.g. 2026-05-28T10:00:00.123456789Z."""
    seconds, nanos = divmod(int(t_ns), 1_000_000_000)
    stamp = datetime.fromtimestamp(seconds, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S")
    return f"{stamp}.{nanos:09d}Z"


_ISO = re.compile(r"^(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?(?:Z|\+00:00)$")


def parse_iso_ns(text: str) -> int:
    """ISO 8601 UTC (Z or +00:00, up to 9 fraction digits) to int64 ns; ValueError if not."""
    match = _ISO.match(text.strip())
    if match is None:
        raise ValueError(f"not an ISO 8601 UTC time: {text!r}")
    base = datetime.strptime(match.group(1), "%Y-%m-%dT%H:%M:%S").replace(tzinfo=UTC)
    fraction = (match.group(2) or "").ljust(9, "0")
    return int(base.timestamp()) * 1_000_000_000 + int(fraction)


def _fixed(value: float, decimals: int) -> str:
    if not math.isfinite(value):
        raise ValueError(f"cannot write a non-finite value {value!r} to an inventory")
    text = f"{value:.{decimals}f}"
    if text.startswith("-") and float(text) == 0.0:
        text = text[1:]
    return text


def format_row(row: InventoryRow) -> list[str]:
    """The CSV fields of one row, with the fixed formatting."""
    return [
        str(row.tree_id),
        _fixed(row.latitude, 8),
        _fixed(row.longitude, 8),
        _fixed(row.east_m, 3),
        _fixed(row.north_m, 3),
        _fixed(row.sigma_east_m, 4),
        _fixed(row.sigma_north_m, 4),
        _fixed(row.rho_en, 4),
        _fixed(row.dbh_cm, 2),
        _fixed(row.sigma_dbh_cm, 3),
        str(row.n_obs),
        row.based_on,
        iso_ns(row.first_seen_ns),
        iso_ns(row.last_seen_ns),
        ";".join(row.units),
    ]


def format_inventory(rows: Sequence[InventoryRow]) -> str:
    """The whole CSV text: header and rows sorted by tree_id."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in sorted(rows, key=lambda r: r.tree_id):
        writer.writerow(format_row(row))
    return buffer.getvalue()


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file in the same folder and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_inventory(path: str | Path, rows: Sequence[InventoryRow]) -> None:
    """Write inventory.csv (or consensus.csv) atomically."""
    write_text_atomic(path, format_inventory(rows))


def _number(text: str, column: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{where}: column '{column}': {text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"{where}: column '{column}': {text!r} is not a finite number")
    return value


def _integer(text: str, column: str, where: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f"{where}: column '{column}': {text!r} is not an integer") from None


def parse_inventory(text: str, source: str = "inventory.csv") -> list[InventoryRow]:
    """Rows of an inventory CSV text; InputError naming ``source`` and the line on bad input."""
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise InputError(f"{source}:1: empty file, expected the header {','.join(COLUMNS)}")
    header = [h.strip() for h in header]
    if tuple(header) != COLUMNS:
        raise InputError(
            f"{source}:1: header {','.join(header)!r} is not the inventory header "
            f"{','.join(COLUMNS)!r} (CONTRACT, same order)"
        )
    rows: list[InventoryRow] = []
    for fields in reader:
        where = f"{source}:{reader.line_num}"
        if not fields or all(not f.strip() for f in fields):
            continue
        if len(fields) != len(COLUMNS):
            raise InputError(f"{where}: {len(fields)} fields, expected {len(COLUMNS)}")
        f = dict(zip(COLUMNS, (v.strip() for v in fields), strict=True))
        try:
            first = parse_iso_ns(f["first_seen"])
            last = parse_iso_ns(f["last_seen"])
        except ValueError as exc:
            raise InputError(f"{where}: column 'first_seen'/'last_seen': {exc}") from None
        row = InventoryRow(
            tree_id=_integer(f["tree_id"], "tree_id", where),
            latitude=_number(f["latitude"], "latitude", where),
            longitude=_number(f["longitude"], "longitude", where),
            east_m=_number(f["east_m"], "east_m", where),
            north_m=_number(f["north_m"], "north_m", where),
            sigma_east_m=_number(f["sigma_east_m"], "sigma_east_m", where),
            sigma_north_m=_number(f["sigma_north_m"], "sigma_north_m", where),
            rho_en=_number(f["rho_en"], "rho_en", where),
            dbh_cm=_number(f["dbh_cm"], "dbh_cm", where),
            sigma_dbh_cm=_number(f["sigma_dbh_cm"], "sigma_dbh_cm", where),
            n_obs=_integer(f["n_obs"], "n_obs", where),
            based_on=f["based_on"],
            first_seen_ns=first,
            last_seen_ns=last,
            units=tuple(u for u in f["units"].split(";") if u),
        )
        for column in ("sigma_east_m", "sigma_north_m", "sigma_dbh_cm"):
            if getattr(row, column) < 0:
                raise InputError(f"{where}: column '{column}': a sigma cannot be negative")
        if not -1.0 <= row.rho_en <= 1.0:
            raise InputError(f"{where}: column 'rho_en': {row.rho_en} is not in [-1, 1]")
        rows.append(row)
    return rows


def read_inventory(path: str | Path) -> list[InventoryRow]:
    """Read an inventory.csv; InputError naming the file (and line) when it is unreadable."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the inventory ({exc})") from exc
    return parse_inventory(text, str(path))
