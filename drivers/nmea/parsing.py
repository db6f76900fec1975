"""NMEA 0183 sentences: checksum, writing, and parsing one sentence to a typed record.

``checksum`` and ``format_sentence`` write sentences; ``split_sentence`` validates the framing,
checksum and address field of one; ``parse(sentence)`` is pure: one sentence to a typed record
(``Gga``, ``Rmc``, ``Gst``, ``Hdt``, ``Ths``, ``Vtg``, ``Gsa``, ``Zda``), any talker. Field
parsing is pynmeagps's.

Error policy: ``parse`` raises ``NmeaError`` (``reason`` attribute: ``"checksum"``,
``"no_checksum"``, ``"malformed"``) for a sentence that is not valid NMEA, and returns None for
a valid sentence of a type the runtime does not use (GSV, GLL, proprietary ``$P...``).
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections.abc import Mapping

import numpy as np
from pynmeagps import NMEAReader
from pynmeagps.exceptions import NMEAMessageError, NMEAParseError, NMEATypeError

from drivers.nmea.errors import NmeaError
from drivers.nmea.records import (
    KNOTS_TO_MPS,
    NS_PER_S,
    FixQuality,
    Gga,
    Gsa,
    Gst,
    Hdt,
    NmeaRecord,
    Rmc,
    Ths,
    Vtg,
    Zda,
)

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
