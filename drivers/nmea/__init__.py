"""NMEA 0183 over a byte stream: framing, checksum, parsing, time and the GNSS track.

The layers, each usable alone (and each in its own module):

- ``NmeaFramer`` (``framer``): arbitrary bytes in (a serial port, a log file), whole
  checksum-valid sentences out (``$``/``!`` up to and including ``*HH``, without CR LF: what
  ``NmeaSentence.sentence`` holds). It skips and counts, by reason, partial lines, non-NMEA text
  (gpsd ``#`` comments, JSON), UBX and RTCM3 frames and other bytes.
- ``parse(sentence)`` (``parsing``): pure; one sentence to a typed record (``records``: ``Gga``,
  ``Rmc``, ``Gst``, ``Hdt``, ``Ths``, ``Vtg``, ``Gsa``, ``Zda``), any talker. Field parsing is
  pynmeagps's.
- ``NmeaClock`` (``clock``): UTC time of day plus the date from RMC/ZDA (or from outside) to
  int64 ns since the Unix epoch, across midnight.
- ``GnssEpochs`` (``solution``): one ``GnssSolution`` per GGA fix, with the GST/HDT/THS/RMC/GSA
  of its epoch; ``track_rows`` and ``write_track_csv`` make track.csv.
- Streams and files: ``read_records`` (pynmeagps's reader contract: bytes in, ``(raw, parsed)``
  out), ``read_nmea_log`` (a log file to dated ``NmeaSentence``s), ``NmeaMessageFactory`` (the
  ``make_message`` of a live ``SerialSource``).

Error policy (``errors``): ``parse`` raises ``NmeaError`` (``reason`` attribute: ``"checksum"``,
``"no_checksum"``, ``"malformed"``) for a sentence that is not valid NMEA, and returns None for
a valid sentence of a type the runtime does not use (GSV, GLL, proprietary ``$P...``). Nothing
else in this package raises on bad input: the framer and the aggregators count and skip.

Everything public is re-exported here: import it from ``drivers.nmea``.
"""

from __future__ import annotations

import logging

from drivers.nmea.clock import NmeaClock, NmeaMessageFactory, read_nmea_log
from drivers.nmea.errors import NmeaError, NmeaTimeError
from drivers.nmea.framer import (
    MAX_SENTENCE,
    MAX_TEXT_LINE,
    UBX_MAX_PAYLOAD,
    NmeaFramer,
    crc24q,
    read_records,
)
from drivers.nmea.parsing import checksum, format_sentence, parse, split_sentence
from drivers.nmea.records import (
    KNOTS_TO_MPS,
    NS_PER_DAY,
    NS_PER_S,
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
    Zda,
)
from drivers.nmea.solution import (
    DEFAULT_UERE_M,
    TRACK_CSV_COLUMNS,
    VDOP_PER_HDOP_FALLBACK,
    GnssEpochs,
    GnssSolution,
    TrackRow,
    track_rows,
    write_track_csv,
)

log = logging.getLogger("drivers.nmea")

__all__ = [
    "DEFAULT_UERE_M",
    "KNOTS_TO_MPS",
    "MAX_SENTENCE",
    "MAX_TEXT_LINE",
    "NS_PER_DAY",
    "NS_PER_S",
    "TIMED_RECORDS",
    "TRACK_CSV_COLUMNS",
    "UBX_MAX_PAYLOAD",
    "VDOP_PER_HDOP_FALLBACK",
    "FixQuality",
    "Gga",
    "GnssEpochs",
    "GnssSolution",
    "Gsa",
    "Gst",
    "Hdt",
    "NmeaClock",
    "NmeaError",
    "NmeaFramer",
    "NmeaMessageFactory",
    "NmeaRecord",
    "NmeaTimeError",
    "Rmc",
    "Ths",
    "TrackRow",
    "Vtg",
    "Zda",
    "checksum",
    "crc24q",
    "format_sentence",
    "log",
    "parse",
    "read_nmea_log",
    "read_records",
    "split_sentence",
    "track_rows",
    "write_track_csv",
]
