"""The NMEA driver's errors.

Error policy: ``parse`` raises ``NmeaError`` (``reason`` attribute: ``"checksum"``,
``"no_checksum"``, ``"malformed"``) for a sentence that is not valid NMEA, and returns None for
a valid sentence of a type the runtime does not use (GSV, GLL, proprietary ``$P...``). Nothing
else in this package raises on bad input: the framer and the aggregators count and skip.
``read_nmea_log`` raises ``NmeaTimeError`` (reason ``"no_date"``) for a log it cannot place in
time.
"""

from __future__ import annotations


class NmeaError(ValueError):
    """A sentence that is not valid NMEA 0183; ``reason`` names the counter it goes to."""

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


class NmeaTimeError(NmeaError):
    """A log whose sentences cannot be placed in time (no date anywhere and none given)."""

    def __init__(self, message: str) -> None:
        super().__init__(message, reason="no_date")
