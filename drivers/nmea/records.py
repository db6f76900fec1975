"""The typed NMEA records ``parse`` returns, one frozen dataclass per sentence type.

``Gga``, ``Rmc``, ``Gst``, ``Hdt``, ``Ths``, ``Vtg``, ``Gsa``, ``Zda``, any talker; ``NmeaRecord``
is their union and ``TIMED_RECORDS`` the types that carry a UTC time of day (``tod_ns``, ns
since midnight). Units: degrees WGS84, metres, m/s, degrees true; the unit constants used to
get there are here too.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from enum import IntEnum

NS_PER_S = 1_000_000_000
NS_PER_DAY = 86_400 * NS_PER_S
KNOTS_TO_MPS = 1852.0 / 3600.0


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
