"""NMEA 0183 out of a byte stream: ``NmeaFramer`` and the ``read_records`` reader.

``NmeaFramer``: arbitrary bytes in (a serial port, a log file), whole checksum-valid sentences
out (``$``/``!`` up to and including ``*HH``, without CR LF: what ``NmeaSentence.sentence``
holds). It skips and counts, by reason, partial lines, non-NMEA text (gpsd ``#`` comments,
JSON), UBX and RTCM3 frames (checked with their own checksums: ``crc24q`` for RTCM3, the 8-bit
Fletcher for UBX) and other bytes. It never raises on bad input.

``read_records`` is pynmeagps's reader contract: bytes in, ``(raw, parsed)`` out.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable, Iterator

import numpy as np

from drivers.nmea.errors import NmeaError
from drivers.nmea.parsing import parse, split_sentence
from drivers.nmea.records import NmeaRecord

MAX_SENTENCE = 256  # bytes from '$' to the checksum; NMEA says 82, real receivers go beyond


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
