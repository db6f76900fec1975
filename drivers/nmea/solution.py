"""The GNSS track: one ``GnssSolution`` per GGA fix, and track.csv.

``GnssEpochs`` groups records into epochs and yields one ``GnssSolution`` per GGA fix, with the
GST/HDT/THS/RMC/GSA of its epoch; ``track_rows`` and ``write_track_csv`` make track.csv. The
aggregators never raise on bad input: they count and skip.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from drivers.messages import NmeaSentence
from drivers.nmea.errors import NmeaError
from drivers.nmea.parsing import parse
from drivers.nmea.records import (
    TIMED_RECORDS,
    FixQuality,
    Gga,
    Gsa,
    Gst,
    Hdt,
    NmeaRecord,
    Rmc,
    Ths,
    Vtg,
)

# Fallback 1-sigma user-equivalent range error per fix quality, metres, for the HDOP-based
# sigma when the receiver sends no GST: sigma_lat = sigma_lon = HDOP * UERE / sqrt(2) (HDOP
# scales the horizontal drms), sigma_h = VDOP * UERE (VDOP from the epoch's GSA, else 2 * HDOP).
# Deliberately conservative; qualities without an entry get no sigma.
DEFAULT_UERE_M: Mapping[FixQuality, float] = {
    FixQuality.SINGLE: 4.0,
    FixQuality.DGPS: 1.0,
    FixQuality.PPS: 2.0,
    FixQuality.RTK_FIXED: 0.03,
    FixQuality.RTK_FLOAT: 0.5,
    FixQuality.DEAD_RECKONING: 10.0,
    FixQuality.SBAS: 1.5,
}
VDOP_PER_HDOP_FALLBACK = 2.0

TRACK_CSV_COLUMNS = (
    "t_ns", "latitude", "longitude", "height_m", "fix_quality",
    "sigma_lat_m", "sigma_lon_m", "sigma_height_m", "heading_deg",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class GnssSolution:
    """One GNSS epoch: the GGA fix with what the other sentences of that epoch add.

    ``t_ns``: UTC ns since the epoch of the fix. WGS84 degrees, ellipsoidal height metres.
    Sigmas are 1-sigma metres (north, east, up); ``sigma_source`` is ``"GST"`` (the receiver's
    own statistics), ``"HDOP"`` (the documented fallback ``DEFAULT_UERE_M``) or ``"none"``.
    ``heading_deg``: true heading from HDT (preferred) or a valid THS, else None.
    """

    t_ns: int
    latitude: float
    longitude: float
    height_m: float | None
    fix_quality: FixQuality
    n_sats: int | None
    hdop: float | None
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_height_m: float | None
    sigma_source: str
    heading_deg: float | None
    heading_source: str | None
    speed_mps: float | None
    course_deg: float | None

    def csv_fields(self) -> list[str]:
        """The row in ``TRACK_CSV_COLUMNS`` order; empty where the receiver did not say."""

        def cell(x: float | None) -> str:
            return "" if x is None else repr(float(x))

        return [
            str(self.t_ns),
            cell(self.latitude),
            cell(self.longitude),
            cell(self.height_m),
            str(int(self.fix_quality)),
            cell(self.sigma_lat_m),
            cell(self.sigma_lon_m),
            cell(self.sigma_height_m),
            cell(self.heading_deg),
        ]


TrackRow = GnssSolution


class _Epoch:
    __slots__ = (
        "emitted", "gga", "gga_ns", "gsa", "gst", "hdt", "kinds", "rmc", "ths", "tod", "vtg",
    )  # fmt: skip

    def __init__(self, tod: int | None) -> None:
        self.tod = tod
        self.kinds: set[str] = set()
        self.emitted = False
        self.gga: Gga | None = None
        self.gga_ns = 0
        self.gst: Gst | None = None
        self.rmc: Rmc | None = None
        self.hdt: Hdt | None = None
        self.ths: Ths | None = None
        self.vtg: Vtg | None = None
        self.gsa: Gsa | None = None


class GnssEpochs:
    """Groups records into epochs and yields one ``GnssSolution`` per valid GGA fix.

    An epoch is the set of timed sentences (GGA, RMC, GST, ZDA) with one time of day, plus the
    untimed ones (HDT, THS, VTG, GSA) that arrive between its first timed sentence and the next
    epoch's. An epoch is complete when a sentence of another time arrives (or at ``flush``), or
    as soon as it holds every kind of sentence the previous complete epoch held: a receiver
    repeats its cycle, so the live pose does not wait a whole GNSS period for the next epoch.
    A sentence that arrives after its epoch was completed that way is counted
    (``after_complete``) and not used. ``counters``: ``solutions``, ``no_fix`` (GGA quality 0 or
    no position), ``duplicate_gga``, ``after_complete``.
    """

    def __init__(self, uere_m: Mapping[FixQuality, float] = DEFAULT_UERE_M) -> None:
        self.uere_m = uere_m
        self.counters: Counter[str] = Counter()
        self._epoch: _Epoch | None = None
        self._cycle: frozenset[str] = frozenset()  # the kinds of the last complete epoch

    def push(self, record: NmeaRecord | None, sensor_ns: int) -> list[GnssSolution]:
        """Add one record (with its sentence's ``sensor_ns``); solutions completed by it."""
        if record is None:
            return []
        done: list[GnssSolution] = []
        tod = getattr(record, "tod_ns", None) if isinstance(record, TIMED_RECORDS) else None
        epoch = self._epoch
        if isinstance(record, TIMED_RECORDS) and tod is None and isinstance(record, Gga):
            # A GGA without time: an epoch of its own.
            done += self.flush()
            epoch = self._epoch = _Epoch(None)
        elif tod is not None:
            if epoch is not None and epoch.tod is None and epoch.gga is None:
                epoch.tod = tod
            elif epoch is None or epoch.tod != tod:
                done += self.flush()
                epoch = self._epoch = _Epoch(tod)
        elif epoch is None:
            epoch = self._epoch = _Epoch(None)
        assert epoch is not None
        if epoch.emitted:
            self.counters["after_complete"] += 1
            return done
        epoch.kinds.add(type(record).__name__)
        if isinstance(record, Gga):
            if epoch.gga is None:
                epoch.gga, epoch.gga_ns = record, sensor_ns
            else:
                self.counters["duplicate_gga"] += 1
        elif isinstance(record, Gst):
            epoch.gst = record
        elif isinstance(record, Rmc):
            epoch.rmc = record
        elif isinstance(record, Hdt):
            epoch.hdt = record
        elif isinstance(record, Ths):
            epoch.ths = record
        elif isinstance(record, Vtg):
            epoch.vtg = record
        elif isinstance(record, Gsa):
            epoch.gsa = record
        if epoch.gga is not None and self._cycle and epoch.kinds >= self._cycle:
            done += self._complete(epoch)
            epoch.emitted = True
        return done

    def flush(self) -> list[GnssSolution]:
        """Complete the open epoch."""
        epoch, self._epoch = self._epoch, None
        if epoch is None or epoch.emitted:
            return []
        return self._complete(epoch)

    def _complete(self, epoch: _Epoch) -> list[GnssSolution]:
        if epoch.gga is None:
            return []
        self._cycle = frozenset(epoch.kinds)
        solution = self._solve(epoch)
        if solution is None:
            self.counters["no_fix"] += 1
            return []
        self.counters["solutions"] += 1
        return [solution]

    def _solve(self, e: _Epoch) -> GnssSolution | None:
        gga = e.gga
        assert gga is not None
        if gga.quality == FixQuality.INVALID or gga.lat_deg is None or gga.lon_deg is None:
            return None
        sig_lat = sig_lon = sig_h = None
        source = "none"
        if e.gst is not None and e.gst.sigma_lat_m is not None and e.gst.sigma_lon_m is not None:
            sig_lat, sig_lon, sig_h = e.gst.sigma_lat_m, e.gst.sigma_lon_m, e.gst.sigma_alt_m
            source = "GST"
        elif gga.hdop is not None and gga.quality in self.uere_m:
            uere = self.uere_m[gga.quality]
            sig_lat = sig_lon = gga.hdop * uere / math.sqrt(2.0)
            vdop = e.gsa.vdop if e.gsa is not None else None
            sig_h = (vdop if vdop is not None else VDOP_PER_HDOP_FALLBACK * gga.hdop) * uere
            source = "HDOP"
        heading, heading_source = None, None
        if e.hdt is not None and e.hdt.heading_deg is not None:
            heading, heading_source = e.hdt.heading_deg, "HDT"
        elif e.ths is not None and e.ths.valid and e.ths.heading_deg is not None:
            heading, heading_source = e.ths.heading_deg, "THS"
        speed = course = None
        if e.rmc is not None and e.rmc.valid:
            speed, course = e.rmc.speed_mps, e.rmc.course_deg
        elif e.vtg is not None:
            speed, course = e.vtg.speed_mps, e.vtg.course_true_deg
        return GnssSolution(
            t_ns=e.gga_ns,
            latitude=gga.lat_deg,
            longitude=gga.lon_deg,
            height_m=gga.height_m,
            fix_quality=gga.quality,
            n_sats=gga.n_sats,
            hdop=gga.hdop,
            sigma_lat_m=sig_lat,
            sigma_lon_m=sig_lon,
            sigma_height_m=sig_h,
            sigma_source=source,
            heading_deg=heading,
            heading_source=heading_source,
            speed_mps=speed,
            course_deg=course,
        )


def track_rows(
    sentences: Iterable[NmeaSentence], epochs: GnssEpochs | None = None
) -> Iterator[TrackRow]:
    """One track row per valid GGA fix in ``sentences`` (in their order); ``t_ns`` is the GGA
    sentence's ``sensor_ns``. Invalid sentences are counted in ``epochs.counters`` by reason;
    pass ``epochs`` to read them."""
    epochs = epochs if epochs is not None else GnssEpochs()
    for msg in sentences:
        try:
            record = parse(msg.sentence)
        except NmeaError as exc:
            epochs.counters[exc.reason] += 1
            continue
        yield from epochs.push(record, msg.sensor_ns)
    yield from epochs.flush()


def write_track_csv(rows: Iterable[TrackRow], path: str | Path) -> int:
    """Write track.csv (``TRACK_CSV_COLUMNS``; ``fix_quality`` is the GGA quality code);
    returns the number of rows written."""
    count = 0
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(TRACK_CSV_COLUMNS)
        for row in rows:
            writer.writerow(row.csv_fields())
            count += 1
    return count
