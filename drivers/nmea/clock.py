"""NMEA time: UTC time of day to int64 ns since the Unix epoch, and dated sentence streams.

``NmeaClock``: UTC time of day plus the date from RMC/ZDA (or from outside) to int64 ns since
the Unix epoch, across midnight. ``read_nmea_log`` turns a log file into dated
``NmeaSentence``s (raising ``NmeaTimeError`` when it cannot be dated); ``NmeaMessageFactory``
is the ``make_message`` of a live ``SerialSource``.
"""

from __future__ import annotations

import calendar
import datetime as dt
from collections import Counter
from pathlib import Path

from drivers.messages import NmeaSentence
from drivers.nmea.errors import NmeaError, NmeaTimeError
from drivers.nmea.framer import NmeaFramer
from drivers.nmea.parsing import parse
from drivers.nmea.records import NS_PER_DAY, NS_PER_S, NmeaRecord, Rmc, Zda


def _day_start_ns(date: dt.date) -> int:
    return calendar.timegm(date.timetuple()) * NS_PER_S


class NmeaClock:
    """Turns a sentence's UTC time of day into int64 ns since the Unix epoch.

    The date comes from RMC/ZDA (``observe``) or from outside (``set_date``, e.g. a pcap or file
    stamp). Between dated sentences the clock follows the time of day across midnight: a time
    more than 12 h before the last one is on the next day (and more than 12 h after, on the day
    before). Without any date, ``resolve`` places the time of day on the UTC day that puts it
    nearest ``near_ns`` (the host clock), or gives None.
    """

    def __init__(self, date: dt.date | None = None) -> None:
        self._day_ns: int | None = None if date is None else _day_start_ns(date)
        self._last_tod: int | None = None

    @property
    def has_date(self) -> bool:
        return self._day_ns is not None

    def set_date(self, date: dt.date, tod_ns: int | None = None) -> None:
        """The UTC date in force at time of day ``tod_ns`` (None: at the start of the day)."""
        self._day_ns = _day_start_ns(date)
        self._last_tod = tod_ns

    def observe(self, record: NmeaRecord | None) -> None:
        """Take the date from an RMC or ZDA that carries one."""
        if isinstance(record, Rmc | Zda) and record.date is not None:
            self.set_date(record.date, record.tod_ns)

    def resolve(self, tod_ns: int, near_ns: int | None = None) -> int | None:
        """ns since the epoch for UTC time of day ``tod_ns``; None when no date is known and no
        ``near_ns`` is given."""
        if self._day_ns is None:
            if near_ns is None:
                return None
            day = (near_ns - tod_ns + NS_PER_DAY // 2) // NS_PER_DAY * NS_PER_DAY
            return day + tod_ns
        if self._last_tod is not None:
            if tod_ns - self._last_tod < -NS_PER_DAY // 2:
                self._day_ns += NS_PER_DAY
            elif tod_ns - self._last_tod > NS_PER_DAY // 2:
                self._day_ns -= NS_PER_DAY
        self._last_tod = tod_ns
        return self._day_ns + tod_ns

    def stamp(self, record: NmeaRecord | None, host_ns: int) -> int:
        """``sensor_ns`` for a sentence read at ``host_ns``: its own UTC time where it has one
        and it can be dated, else ``host_ns``."""
        self.observe(record)
        tod = getattr(record, "tod_ns", None)
        if tod is None:
            return host_ns
        t = self.resolve(tod, near_ns=host_ns)
        return host_ns if t is None else t


class NmeaMessageFactory:
    """``make_message`` for ``SerialSource``: sentence bytes + host stamp -> ``NmeaSentence``
    whose ``sensor_ns`` is the sentence's UTC time (``NmeaClock``). Counts parse failures in
    ``counters`` (the sentence is still passed on: it is raw data)."""

    def __init__(self, clock: NmeaClock | None = None) -> None:
        self.clock = clock if clock is not None else NmeaClock()
        self.counters: Counter[str] = Counter()

    def __call__(self, sentence: bytes, host_ns: int) -> NmeaSentence:
        try:
            record = parse(sentence)
        except NmeaError as exc:
            self.counters[exc.reason] += 1
            record = None
        return NmeaSentence(
            host_ns=host_ns, sensor_ns=self.clock.stamp(record, host_ns), sentence=sentence
        )


def read_nmea_log(
    data: bytes | str | Path,
    *,
    date: dt.date | None = None,
    framer: NmeaFramer | None = None,
) -> list[NmeaSentence]:
    """The sentences of an NMEA log (bytes, or a path) as ``NmeaSentence``s.

    A text log has no receive stamps, so ``host_ns = sensor_ns``: the sentence's UTC time,
    dated from the first RMC/ZDA date in the log (or ``date`` where the log has none); a
    sentence without time gets the time of the last timed one before it (the first timed one
    for those at the start). Raises ``NmeaTimeError`` when no date can be found. Pass a
    ``framer`` to read its skip counters.
    """
    raw = data if isinstance(data, bytes) else Path(data).read_bytes()
    framer = framer if framer is not None else NmeaFramer()
    lines = framer.feed(raw) + framer.flush()
    records: list[NmeaRecord | None] = []
    for line in lines:
        try:
            records.append(parse(line))
        except NmeaError as exc:  # the framer validated these; count anything left
            framer.counters[exc.reason] += 1
            records.append(None)
    clock = NmeaClock()
    anchor = next(
        (r for r in records if isinstance(r, Rmc | Zda) and r.date is not None and r.tod_ns),
        None,
    )
    if anchor is not None:
        clock.observe(anchor)
    elif date is not None:
        first_tod = next((r.tod_ns for r in records if getattr(r, "tod_ns", None) is not None), 0)
        clock.set_date(date, first_tod)
    else:
        raise NmeaTimeError("the log has no RMC or ZDA date: give the date it was recorded")
    stamps: list[int | None] = []
    for record in records:
        clock.observe(record)
        tod = getattr(record, "tod_ns", None)
        stamps.append(None if tod is None else clock.resolve(tod))
    known = [s for s in stamps if s is not None]
    if not known:
        raise NmeaTimeError("the log has no sentence with a UTC time")
    last = known[0]
    out = []
    for line, stamp in zip(lines, stamps, strict=True):
        last = stamp if stamp is not None else last
        out.append(NmeaSentence(host_ns=last, sensor_ns=last, sentence=line))
    return out
