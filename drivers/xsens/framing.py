"""Xbus framing: building, checking and splitting frames out of a byte stream.

Xbus frame: ``PRE(0xFA) BID MID LEN [EXTLEN_HI EXTLEN_LO] DATA CS``. ``LEN == 0xFF`` means the
payload length is the big-endian uint16 that follows. The checksum makes the sum of every byte
from BID to CS (inclusive) 0 modulo 256.

``xbus_frame`` builds one frame, ``parse_frame`` checks and splits one (raising
``XsensFrameError`` for anything that is not one whole valid frame), ``XbusFramer`` splits bytes
into frames (never raising: it counts what it skips in ``counters``) and ``read_xbus_stream``
yields the frames of a raw stream.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

from drivers.xsens.errors import XsensError, XsensFrameError
from drivers.xsens.xdi import BID_MASTER, EXTENDED_LENGTH, MAX_PAYLOAD, PREAMBLE


def xbus_checksum(body: bytes) -> int:
    """The checksum byte for ``body`` = BID..last data byte: makes the frame sum 0 mod 256."""
    return (-sum(body)) & 0xFF


def xbus_frame(mid: int, payload: bytes, *, bid: int = BID_MASTER) -> bytes:
    """One Xbus frame carrying ``payload``; uses the extended length form when it needs one
    (payload of 255 bytes or more)."""
    if not 0 <= mid <= 0xFF or not 0 <= bid <= 0xFF:
        raise XsensError(f"bid {bid} / mid {mid} must each fit one byte")
    n = len(payload)
    if n > 0xFFFF:
        raise XsensError(f"payload of {n} bytes exceeds the Xbus maximum of 65535")
    if n < EXTENDED_LENGTH:
        body = bytes((bid, mid, n)) + payload
    else:
        body = bytes((bid, mid, EXTENDED_LENGTH, n >> 8, n & 0xFF)) + payload
    return bytes((PREAMBLE,)) + body + bytes((xbus_checksum(body),))


@dataclass(frozen=True, slots=True)
class XbusFrame:
    """The fields of one valid Xbus frame."""

    bid: int
    mid: int
    payload: bytes


def _frame_extent(buf: bytes | bytearray, i: int) -> tuple[int, int] | None:
    """(header length, total length) of the frame whose preamble is at ``buf[i]``; None when
    the header is not complete yet."""
    if len(buf) - i < 4:
        return None
    n = buf[i + 3]
    if n != EXTENDED_LENGTH:
        return 4, 4 + n + 1
    if len(buf) - i < 6:
        return None
    n = (buf[i + 4] << 8) | buf[i + 5]
    return 6, 6 + n + 1


def parse_frame(frame: bytes) -> XbusFrame:
    """Split one whole Xbus frame; raises ``XsensFrameError`` when it is not exactly one valid
    frame (preamble, length, checksum)."""
    if len(frame) < 5 or frame[0] != PREAMBLE:
        raise XsensFrameError(f"not an Xbus frame: {len(frame)} bytes, starts {frame[:1].hex()}")
    extent = _frame_extent(frame, 0)
    if extent is None:
        raise XsensFrameError("truncated extended-length header")
    header, total = extent
    if total != len(frame):
        raise XsensFrameError(f"length field says {total} bytes, frame has {len(frame)}")
    if sum(frame[1:]) & 0xFF:
        raise XsensFrameError(f"checksum mismatch (sum 0x{sum(frame[1:]) & 0xFF:02x})")
    return XbusFrame(bid=frame[1], mid=frame[2], payload=bytes(frame[header:-1]))


class XbusFramer:
    """Splits an Xbus byte stream into whole frames, resynchronising after garbage.

    ``feed(data)`` returns the frames completed by ``data`` (bytes, preamble to checksum). A
    preamble whose length exceeds ``max_payload`` or whose checksum fails is dropped one byte at
    a time and the scan goes on from the next byte, so a frame hidden behind a false preamble is
    still found. With ``bid`` set (default 0xFF, what an MTi sends on its serial port), a
    preamble followed by another bus id is rejected too, which makes a false frame in garbage
    256 times rarer than the 8-bit checksum alone would. ``counters`` holds ``frames``,
    ``garbage_bytes``, and one count per rejected preamble byte: ``bad_bid``, ``oversize``,
    ``checksum``. Every byte fed is accounted for: after ``flush``, bytes fed = bytes in frames +
    ``garbage_bytes`` + ``bad_bid`` + ``oversize`` + ``checksum``.
    """

    def __init__(self, *, max_payload: int = MAX_PAYLOAD, bid: int | None = BID_MASTER) -> None:
        self.max_payload = max_payload
        self.bid = bid
        self.counters: Counter[str] = Counter()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        i = 0
        while True:
            j = buf.find(PREAMBLE, i)
            if j < 0:
                self.counters["garbage_bytes"] += len(buf) - i
                i = len(buf)
                break
            if j > i:
                self.counters["garbage_bytes"] += j - i
            i = j
            if self.bid is not None and len(buf) - i >= 2 and buf[i + 1] != self.bid:
                self.counters["bad_bid"] += 1
                i += 1
                continue
            extent = _frame_extent(buf, i)
            if extent is None:
                break
            header, total = extent
            if total - header - 1 > self.max_payload:
                self.counters["oversize"] += 1
                i += 1
                continue
            if len(buf) - i < total:
                break
            if sum(memoryview(buf)[i + 1 : i + total]) & 0xFF:
                self.counters["checksum"] += 1
                i += 1
                continue
            frames.append(bytes(buf[i : i + total]))
            self.counters["frames"] += 1
            i += total
        del buf[:i]
        return frames

    def flush(self) -> list[bytes]:
        """End of stream: the preamble of a frame the stream never completed is garbage; the
        scan goes on behind it, so a false length field at the end hides no frame. Returns the
        frames found that way and leaves the buffer empty."""
        frames: list[bytes] = []
        while self._buf:
            self.counters["garbage_bytes"] += 1
            del self._buf[:1]
            frames += self.feed(b"")
        return frames


def read_xbus_stream(data: bytes, framer: XbusFramer | None = None) -> Iterator[bytes]:
    """Whole frames in a raw Xbus byte stream (e.g. a file); pass a ``framer`` to read its
    counters."""
    framer = framer if framer is not None else XbusFramer()
    yield from framer.feed(data)
    yield from framer.flush()
