"""NMEA 0183 over a byte stream: framing, checksum, parsing, time and the GNSS track.

The layers, each usable alone:

- ``NmeaFramer``: arbitrary bytes in (a serial port, a log file), whole checksum-valid sentences
  out (``$``/``!`` up to and including ``*HH``, without CR LF: what ``NmeaSentence.sentence``
  holds). It skips and counts, by reason, partial lines, non-NMEA text (gpsd ``#`` comments,
  JSON), UBX and RTCM3 frames and other bytes.
- ``parse(sentence)``: pure; one sentence to a typed record (``Gga``, ``Rmc``, ``Gst``,
  ``Hdt``, ``Ths``, ``Vtg``, ``Gsa``, ``Zda``), any talker. Field parsing is pynmeagps's.
- ``NmeaClock``: UTC time of day plus the date from RMC/ZDA (or from outside) to int64 ns since
  the Unix epoch, across midnight.
- ``GnssEpochs``: one ``GnssSolution`` per GGA fix, with the GST/HDT/THS/RMC/GSA of its epoch;
  ``track_rows`` and ``write_track_csv`` make track.csv.
- Streams and files: ``read_records`` (pynmeagps's reader contract: bytes in, ``(raw, parsed)``
  out), ``read_nmea_log`` (a log file to dated ``NmeaSentence``s), ``NmeaMessageFactory`` (the
  ``make_message`` of a live ``SerialSource``).

Error policy: ``parse`` raises ``NmeaError`` (``reason`` attribute: ``"checksum"``,
``"no_checksum"``, ``"malformed"``) for a sentence that is not valid NMEA, and returns None for
a valid sentence of a type the runtime does not use (GSV, GLL, proprietary ``$P...``). Nothing
else in this module raises on bad input: the framer and the aggregators count and skip.
"""

from __future__ import annotations

import calendar
import csv
import datetime as dt
import logging
import math
import re
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np
from pynmeagps import NMEAReader
from pynmeagps.exceptions import NMEAMessageError, NMEAParseError, NMEATypeError

from drivers.messages import NmeaSentence

log = logging.getLogger("drivers.nmea")

NS_PER_S = 1_000_000_000
NS_PER_DAY = 86_400 * NS_PER_S
KNOTS_TO_MPS = 1852.0 / 3600.0
MAX_SENTENCE = 256  # bytes from '$' to the checksum; NMEA says 82, real receivers go beyond


class NmeaError(ValueError):
    """A sentence that is not valid NMEA 0183; ``reason`` names the counter it goes to."""

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


class NmeaTimeError(NmeaError):
    """A log whose sentences cannot be placed in time (no date anywhere and none given)."""

    def __init__(self, message: str) -> None:
        super().__init__(message, reason="no_date")


# --------------------------------------------------------------------------- checksum, writing


def checksum(body: bytes) -> int:
    """NMEA 0183 checksum: XOR of every byte between ``$``/``!`` and ``*`` (exclusive)."""
    if not body:
        return 0
    return int(np.bitwise_xor.reduce(np.frombuffer(body, dtype=np.uint8)))


def format_sentence(body: str) -> bytes:
    """``b"$" + body + b"*HH\\r\\n"`` with the checksum ``HH`` (two upper-case hex digits).

    ``body`` is everything between ``$`` and ``*``, e.g. ``"GPHDT,123.4,T"``.
    """
    raw = body.encode("ascii")
    return b"$" + raw + b"*%02X\r\n" % checksum(raw)


# --------------------------------------------------------------------------- record model


class FixQuality(IntEnum):
    """GGA quality indicator (NMEA 0183; 9 is the common vendor extension for SBAS)."""

    INVALID = 0
    SINGLE = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    DEAD_RECKONING = 6
    MANUAL = 7
    SIMULATION = 8
    SBAS = 9


@dataclass(frozen=True, slots=True)
class Gga:
    """GGA fix. ``tod_ns``: UTC time of day, ns since midnight. Degrees WGS84, metres;
    ``height_m`` is the ellipsoidal height = altitude above MSL + geoid separation (the altitude
    alone where the receiver gives no separation)."""

    talker: str
    tod_ns: int | None
    lat_deg: float | None
    lon_deg: float | None
    altitude_msl_m: float | None
    geoid_separation_m: float | None
    height_m: float | None
    quality: FixQuality
    n_sats: int | None
    hdop: float | None
    diff_age_s: float | None


@dataclass(frozen=True, slots=True)
class Rmc:
    """RMC: time of day (ns), date, ``valid`` (status A), position, speed m/s, course over
    ground degrees true, FAA mode letter."""

    talker: str
    tod_ns: int | None
    date: dt.date | None
    valid: bool
    lat_deg: float | None
    lon_deg: float | None
    speed_mps: float | None
    course_deg: float | None
    mode: str


@dataclass(frozen=True, slots=True)
class Gst:
    """GST pseudorange error statistics, 1-sigma metres; orientation of the semi-major axis in
    degrees from true north."""

    talker: str
    tod_ns: int | None
    rms_m: float | None
    semi_major_m: float | None
    semi_minor_m: float | None
    orientation_deg: float | None
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_alt_m: float | None


@dataclass(frozen=True, slots=True)
class Hdt:
    """HDT true heading, degrees (no time field: it belongs to the epoch it arrives in)."""

    talker: str
    heading_deg: float | None


@dataclass(frozen=True, slots=True)
class Ths:
    """THS true heading, degrees, with the mode indicator (A autonomous, E estimated/dead
    reckoning, M manual, S simulator, V not valid); ``valid`` is True for A and E."""

    talker: str
    heading_deg: float | None
    mode: str
    valid: bool


@dataclass(frozen=True, slots=True)
class Vtg:
    """VTG course over ground (degrees true and magnetic) and speed over ground (m/s)."""

    talker: str
    course_true_deg: float | None
    course_mag_deg: float | None
    speed_mps: float | None
    mode: str


@dataclass(frozen=True, slots=True)
class Gsa:
    """GSA: selection mode (M/A), fix type (1 none, 2 2D, 3 3D), satellites used, DOPs,
    system id (NMEA 4.11, None before)."""

    talker: str
    selection_mode: str
    fix_type: int | None
    satellites: tuple[int, ...]
    pdop: float | None
    hdop: float | None
    vdop: float | None
    system_id: int | None


@dataclass(frozen=True, slots=True)
class Zda:
    """ZDA: UTC time of day (ns) and date."""

    talker: str
    tod_ns: int | None
    date: dt.date | None


NmeaRecord = Gga | Rmc | Gst | Hdt | Ths | Vtg | Gsa | Zda
TIMED_RECORDS = (Gga, Rmc, Gst, Zda)


# --------------------------------------------------------------------------- parsing

_SENTENCE_RE = re.compile(rb"[$!]([\x20-\x29\x2b-\x7e]*)\*([0-9A-Fa-f]{2})")
_ADDRESS_RE = re.compile(r"[A-Z][A-Z0-9]{1,5}")
_SUPPORTED = frozenset({"GGA", "RMC", "GST", "HDT", "THS", "VTG", "GSA", "ZDA"})
_PYNMEAGPS_ERRORS = (
    NMEAMessageError,
    NMEAParseError,
    NMEATypeError,
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    AttributeError,
)


def _num(value: object) -> float | None:
    """A finite float from a pynmeagps field, None where the field is empty or garbled."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    x = float(value)
    return x if math.isfinite(x) else None


def _int(value: object) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _text(value: object) -> str:
    return value if isinstance(value, str) else ""


def _tod_ns(value: object) -> int | None:
    if not isinstance(value, dt.time):
        return None
    seconds = (value.hour * 60 + value.minute) * 60 + value.second
    return seconds * NS_PER_S + value.microsecond * 1000


def _date(value: object) -> dt.date | None:
    return value if isinstance(value, dt.date) and not isinstance(value, dt.datetime) else None


def split_sentence(sentence: bytes) -> tuple[str, str]:
    """Validate framing and checksum of one sentence (CR LF optional); return
    ``(talker, formatter)`` (``("P", "XXXX")`` for proprietary ``$P...``).

    Raises ``NmeaError`` with reason ``no_checksum``, ``checksum`` or ``malformed``.
    """
    line = sentence.rstrip(b"\r\n")
    match = _SENTENCE_RE.fullmatch(line)
    if match is None:
        if line[:1] in (b"$", b"!") and b"*" not in line:
            raise NmeaError(f"no checksum: {line[:40]!r}", "no_checksum")
        raise NmeaError(f"not an NMEA sentence: {line[:40]!r}", "malformed")
    body, given = match.group(1), int(match.group(2), 16)
    if checksum(body) != given:
        raise NmeaError(
            f"checksum 0x{given:02X} != computed 0x{checksum(body):02X}: {line[:40]!r}", "checksum"
        )
    address = body.split(b",", 1)[0].decode("ascii")
    if _ADDRESS_RE.fullmatch(address) is None:
        raise NmeaError(f"bad address field {address!r}", "malformed")
    if address.startswith("P"):
        return "P", address[1:]
    if len(address) != 5:
        raise NmeaError(f"bad address field {address!r}", "malformed")
    return address[:2], address[2:]


def parse(sentence: bytes) -> NmeaRecord | None:
    """One NMEA sentence (with or without CR LF) to its record; None for a valid sentence of a
    type the runtime does not use. Raises ``NmeaError`` for invalid input (see module)."""
    talker, formatter = split_sentence(sentence)
    if talker == "P" or formatter not in _SUPPORTED:
        return None
    line = sentence.rstrip(b"\r\n") + b"\r\n"
    try:
        msg = NMEAReader.parse(line, validate=0)
    except _PYNMEAGPS_ERRORS as exc:
        raise NmeaError(f"{formatter}: {exc}", "malformed") from exc
    if msg is None:
        raise NmeaError(f"{formatter}: not decodable", "malformed")
    fields = msg.__dict__
    return _BUILDERS[formatter](talker, fields)


def _build_gga(talker: str, f: Mapping[str, object]) -> Gga:
    quality = _int(f.get("quality"))
    if quality is None or quality not in FixQuality._value2member_map_:
        raise NmeaError(f"GGA quality {f.get('quality')!r} is not a known value", "malformed")
    alt, sep = _num(f.get("alt")), _num(f.get("sep"))
    lat, lon = _num(f.get("lat")), _num(f.get("lon"))
    if (lat is not None and not -90.0 <= lat <= 90.0) or (
        lon is not None and not -180.0 <= lon <= 180.0
    ):
        lat = lon = None
    return Gga(
        talker=talker,
        tod_ns=_tod_ns(f.get("time")),
        lat_deg=lat,
        lon_deg=lon,
        altitude_msl_m=alt,
        geoid_separation_m=sep,
        height_m=None if alt is None else round(alt + (sep or 0.0), 6),
        quality=FixQuality(quality),
        n_sats=_int(f.get("numSV")),
        hdop=_num(f.get("HDOP")),
        diff_age_s=_num(f.get("diffAge")),
    )


def _build_rmc(talker: str, f: Mapping[str, object]) -> Rmc:
    speed = _num(f.get("spd"))
    return Rmc(
        talker=talker,
        tod_ns=_tod_ns(f.get("time")),
        date=_date(f.get("date")),
        valid=_text(f.get("status")) == "A",
        lat_deg=_num(f.get("lat")),
        lon_deg=_num(f.get("lon")),
        speed_mps=None if speed is None else speed * KNOTS_TO_MPS,
        course_deg=_num(f.get("cog")),
        mode=_text(f.get("posMode")),
    )


def _build_gst(talker: str, f: Mapping[str, object]) -> Gst:
    return Gst(
        talker=talker,
        tod_ns=_tod_ns(f.get("time")),
        rms_m=_num(f.get("rangeRms")),
        semi_major_m=_num(f.get("stdMajor")),
        semi_minor_m=_num(f.get("stdMinor")),
        orientation_deg=_num(f.get("orient")),
        sigma_lat_m=_num(f.get("stdLat")),
        sigma_lon_m=_num(f.get("stdLong")),
        sigma_alt_m=_num(f.get("stdAlt")),
    )


def _build_hdt(talker: str, f: Mapping[str, object]) -> Hdt:
    return Hdt(talker=talker, heading_deg=_num(f.get("headingT")))


def _build_ths(talker: str, f: Mapping[str, object]) -> Ths:
    mode = _text(f.get("mi"))
    return Ths(talker=talker, heading_deg=_num(f.get("headt")), mode=mode, valid=mode in "AE")


def _build_vtg(talker: str, f: Mapping[str, object]) -> Vtg:
    kmh = _num(f.get("sogk"))
    knots = _num(f.get("sogn"))
    if kmh is not None:
        speed: float | None = kmh / 3.6
    else:
        speed = None if knots is None else knots * KNOTS_TO_MPS
    return Vtg(
        talker=talker,
        course_true_deg=_num(f.get("cogt")),
        course_mag_deg=_num(f.get("cogm")),
        speed_mps=speed,
        mode=_text(f.get("posMode")),
    )


def _build_gsa(talker: str, f: Mapping[str, object]) -> Gsa:
    sats = tuple(s for s in (_int(f.get(f"svid_{k:02d}")) for k in range(1, 13)) if s is not None)
    return Gsa(
        talker=talker,
        selection_mode=_text(f.get("opMode")),
        fix_type=_int(f.get("navMode")),
        satellites=sats,
        pdop=_num(f.get("PDOP")),
        hdop=_num(f.get("HDOP")),
        vdop=_num(f.get("VDOP")),
        system_id=_int(f.get("systemId")),
    )


def _build_zda(talker: str, f: Mapping[str, object]) -> Zda:
    day, month, year = _int(f.get("day")), _int(f.get("month")), _int(f.get("year"))
    date = None
    if day is not None and month is not None and year is not None:
        try:
            date = dt.date(year, month, day)
        except ValueError:
            date = None
    return Zda(talker=talker, tod_ns=_tod_ns(f.get("time")), date=date)


_BUILDERS = {
    "GGA": _build_gga,
    "RMC": _build_rmc,
    "GST": _build_gst,
    "HDT": _build_hdt,
    "THS": _build_ths,
    "VTG": _build_vtg,
    "GSA": _build_gsa,
    "ZDA": _build_zda,
}


# --------------------------------------------------------------------------- framing

_PRINTABLE_RUN = re.compile(rb"[\x20-\x7e]*")
_TEXT_RUN = re.compile(rb"[\x20\x22\x23\x25-\x7e\t]*")  # printable, without '$' and '!'
_BINARY_RUN = re.compile(rb"[^\x20-\x7e\t\r\n\xb5\xd3]+")
UBX_MAX_PAYLOAD = 8192
MAX_TEXT_LINE = 4096


def _crc24q_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= 0x1864CFB
        table.append(crc & 0xFFFFFF)
    return table


_CRC24Q = _crc24q_table()


def crc24q(data: bytes) -> int:
    """CRC-24Q (RTCM 10403.x); a table-driven loop over the bytes (a CRC is sequential)."""
    crc = 0
    table = _CRC24Q
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ table[(crc >> 16) ^ byte]
    return crc


def _ubx_checksum_ok(frame: bytes | bytearray | memoryview) -> bool:
    """8-bit Fletcher over class..payload equals the last two bytes (vectorised)."""
    body = np.frombuffer(bytes(frame[2:-2]), dtype=np.uint8).astype(np.int64)
    n = body.size
    ck_a = int(body.sum()) & 0xFF
    ck_b = int((body * np.arange(n, 0, -1)).sum()) & 0xFF
    return ck_a == frame[-2] and ck_b == frame[-1]


_RESTART = re.compile(rb"\$|![A-Z]{2}")  # '!' starts a sentence only before a talker id


def _next_start(buf: bytearray, start: int, end: int) -> int:
    """Position of the next sentence start in ``buf[start:end]``, -1 if none."""
    match = _RESTART.search(buf, start, end)
    return -1 if match is None else match.start()


class NmeaFramer:
    """Splits a byte stream into NMEA sentences (without CR LF), checksum-validated.

    Tolerates partial lines, non-NMEA text lines and binary frames interleaved. ``counters``
    (a ``Counter``) counts ``sentences`` and everything skipped: ``checksum``, ``no_checksum``,
    ``partial`` (a ``$``/``!`` start cut short by a non-text byte or a new start), ``oversize``,
    ``comment`` (text lines starting with ``#``), ``non_nmea`` (other text), ``ubx``, ``rtcm3``
    (whole frames with valid checksums), ``garbage_bytes`` (any other byte).

    A binary frame is only skipped as a whole once its checksum proves it; until then its first
    byte is treated as garbage and the scan goes on at the next byte, so no sentence is lost to a
    byte that merely looks like a UBX or RTCM3 header.
    """

    def __init__(self, *, max_sentence: int = MAX_SENTENCE) -> None:
        self.max_sentence = max_sentence
        self.counters: Counter[str] = Counter()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Sentences completed by ``data``, in stream order."""
        buf = self._buf
        buf += data
        out: list[bytes] = []
        i = self._scan(buf, out, final=False)
        del buf[:i]
        return out

    def flush(self) -> list[bytes]:
        """End of stream: a last line without CR LF still counts; the rest is counted."""
        buf = self._buf
        out: list[bytes] = []
        i = self._scan(buf, out, final=True)
        if i < len(buf):
            self.counters["partial"] += 1
        buf.clear()
        return out

    def _scan(self, buf: bytearray, out: list[bytes], *, final: bool) -> int:
        counters = self.counters
        n = len(buf)
        i = 0
        while i < n:
            b = buf[i]
            if b in (0x0D, 0x0A):
                i += 1
            elif b in (0x24, 0x21):  # '$' or '!'
                j = _PRINTABLE_RUN.match(buf, i + 1).end()
                restart = _next_start(buf, i + 1, j)
                if restart >= 0:
                    counters["partial"] += 1
                    i = restart
                    continue
                if j - i > self.max_sentence:
                    counters["oversize"] += 1
                    i = j
                    continue
                if j == n and not final:
                    break
                if j < n and buf[j] not in (0x0D, 0x0A):
                    counters["partial"] += 1
                    i = j
                    continue
                self._emit(bytes(buf[i:j]), out)
                i = j
            elif b == 0xB5:
                step = self._binary_ubx(buf, i, final)
                if step == 0:
                    break
                i += step
            elif b == 0xD3:
                step = self._binary_rtcm3(buf, i, final)
                if step == 0:
                    break
                i += step
            elif 0x20 <= b <= 0x7E or b == 0x09:
                j = _TEXT_RUN.match(buf, i).end()
                if j == n and not final and j - i <= MAX_TEXT_LINE:
                    break
                counters["comment" if b == 0x23 else "non_nmea"] += 1
                i = j
            else:
                j = _BINARY_RUN.match(buf, i).end()
                j = max(j, i + 1)
                counters["garbage_bytes"] += j - i
                i = j
        return i

    def _emit(self, line: bytes, out: list[bytes]) -> None:
        try:
            split_sentence(line)
        except NmeaError as exc:
            self.counters[exc.reason] += 1
            return
        self.counters["sentences"] += 1
        out.append(line)

    def _binary_ubx(self, buf: bytearray, i: int, final: bool) -> int:
        """Bytes to skip at a 0xB5 (0: wait for more data)."""
        n = len(buf)
        if n - i < 6:
            if final or (n - i >= 2 and buf[i + 1] != 0x62):
                self.counters["garbage_bytes"] += 1
                return 1
            return 0
        length = buf[i + 4] | (buf[i + 5] << 8)
        if buf[i + 1] != 0x62 or length > UBX_MAX_PAYLOAD:
            self.counters["garbage_bytes"] += 1
            return 1
        total = 8 + length
        if n - i < total:
            if final:
                self.counters["garbage_bytes"] += 1
                return 1
            return 0
        if _ubx_checksum_ok(memoryview(buf)[i : i + total]):
            self.counters["ubx"] += 1
            return total
        self.counters["garbage_bytes"] += 1
        return 1

    def _binary_rtcm3(self, buf: bytearray, i: int, final: bool) -> int:
        """Bytes to skip at a 0xD3 (0: wait for more data)."""
        n = len(buf)
        if n - i < 3:
            if final or (n - i >= 2 and buf[i + 1] & 0xFC):
                self.counters["garbage_bytes"] += 1
                return 1
            return 0
        if buf[i + 1] & 0xFC:
            self.counters["garbage_bytes"] += 1
            return 1
        length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
        total = 3 + length + 3
        if n - i < total:
            if final:
                self.counters["garbage_bytes"] += 1
                return 1
            return 0
        frame = bytes(buf[i : i + total])
        if crc24q(frame[:-3]) == int.from_bytes(frame[-3:], "big"):
            self.counters["rtcm3"] += 1
            return total
        self.counters["garbage_bytes"] += 1
        return 1


def read_records(
    chunks: Iterable[bytes], framer: NmeaFramer | None = None
) -> Iterator[tuple[bytes, NmeaRecord | None]]:
    """The reader contract: a byte stream in (any chunking), ``(raw, parsed)`` out for every
    valid sentence (``parsed`` None for types the runtime does not use). Whatever is skipped
    is counted in ``framer.counters``; pass a ``framer`` to read them."""
    framer = framer if framer is not None else NmeaFramer()

    def records(lines: list[bytes]) -> Iterator[tuple[bytes, NmeaRecord | None]]:
        for line in lines:
            try:
                yield line, parse(line)
            except NmeaError as exc:
                framer.counters[exc.reason] += 1

    for chunk in chunks:
        yield from records(framer.feed(chunk))
    yield from records(framer.flush())


# --------------------------------------------------------------------------- time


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


# --------------------------------------------------------------------------- GNSS solution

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
    __slots__ = ("gga", "gga_ns", "gsa", "gst", "hdt", "rmc", "ths", "tod", "vtg")

    def __init__(self, tod: int | None) -> None:
        self.tod = tod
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
    epoch's. An epoch is complete when a sentence of another time arrives (or at ``flush``).
    ``counters``: ``solutions``, ``no_fix`` (GGA quality 0 or no position), ``duplicate_gga``.
    """

    def __init__(self, uere_m: Mapping[FixQuality, float] = DEFAULT_UERE_M) -> None:
        self.uere_m = uere_m
        self.counters: Counter[str] = Counter()
        self._epoch: _Epoch | None = None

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
        return done

    def flush(self) -> list[GnssSolution]:
        """Complete the open epoch."""
        epoch, self._epoch = self._epoch, None
        if epoch is None or epoch.gga is None:
            return []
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
