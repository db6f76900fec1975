"""Xbus frames as ``XbusMessage``s, placed in time.

``xbus_message`` is the ``make_message`` of a live ``SerialSource``; ``read_xbus_log`` places
the frames of a raw log in time (UtcTime, else SampleTimeFine ticks of 10 kHz) and raises
``XsensTimeError`` when nothing can be placed.
"""

from __future__ import annotations

from pathlib import Path

from drivers.messages import XbusMessage
from drivers.xsens.decode import MtData2, decode_mtdata2
from drivers.xsens.errors import XsensFrameError, XsensTimeError
from drivers.xsens.framing import XbusFramer, parse_frame, read_xbus_stream
from drivers.xsens.xdi import MID_MTDATA2, SAMPLE_TIME_FINE_HZ


def xbus_message(frame: bytes, host_ns: int) -> XbusMessage:
    """``XbusMessage`` for one frame read at ``host_ns``; ``sensor_ns`` is the frame's UtcTime
    where it carries a valid one, else ``host_ns``. Usable as a ``SerialSource`` message
    factory."""
    sensor_ns = host_ns
    try:
        parsed = parse_frame(frame)
    except XsensFrameError:
        parsed = None
    if parsed is not None and parsed.mid == MID_MTDATA2:
        data = decode_mtdata2(parsed.payload)
        if data.utc_ns is not None and data.utc_valid:
            sensor_ns = data.utc_ns
    return XbusMessage(host_ns=host_ns, sensor_ns=sensor_ns, frame=bytes(frame))


def _signed_ticks(delta: int) -> int:
    """A SampleTimeFine difference (mod 2**32) as the nearest signed value."""
    return ((delta + 2**31) % 2**32) - 2**31


def read_xbus_log(
    data: bytes | str | Path, *, start_ns: int | None = None, framer: XbusFramer | None = None
) -> list[XbusMessage]:
    """The frames of a raw Xbus byte stream (bytes, or a path) as ``XbusMessage``s.

    A raw log has no receive stamps, so ``host_ns = sensor_ns`` = the frame's valid UtcTime;
    a frame without one is placed from its SampleTimeFine (10 kHz) relative to the last frame
    that had both (the first such frame for those before it), or relative to ``start_ns`` (the
    first SampleTimeFine of the log is taken to be at ``start_ns``) where the log has no
    UtcTime at all; a frame with neither gets the time of the frame before it. Raises
    ``XsensTimeError`` when nothing can be placed. Pass a ``framer`` to read its counters.
    """
    raw = data if isinstance(data, bytes) else Path(data).read_bytes()
    frames = list(read_xbus_stream(raw, framer))
    decoded: list[MtData2 | None] = []
    for frame in frames:
        parsed = parse_frame(frame)  # the framer only yields valid frames
        decoded.append(decode_mtdata2(parsed.payload) if parsed.mid == MID_MTDATA2 else None)
    anchor: tuple[int, int] | None = None  # (utc_ns, sample_time_fine)
    for d in decoded:
        if (
            d is not None
            and d.utc_valid
            and d.utc_ns is not None
            and d.sample_time_fine is not None
        ):
            anchor = (d.utc_ns, d.sample_time_fine)
            break
    if anchor is None and start_ns is not None:
        first_stf = next((d.sample_time_fine for d in decoded if d and d.sample_time_fine), None)
        anchor = None if first_stf is None else (start_ns, first_stf)
    stamps: list[int | None] = []
    for d in decoded:
        t: int | None = None
        if d is not None and d.utc_valid and d.utc_ns is not None:
            t = d.utc_ns
            if d.sample_time_fine is not None:
                anchor = (d.utc_ns, d.sample_time_fine)
        elif d is not None and d.sample_time_fine is not None and anchor is not None:
            ticks = _signed_ticks(d.sample_time_fine - anchor[1])
            t = anchor[0] + ticks * (1_000_000_000 // SAMPLE_TIME_FINE_HZ)
        stamps.append(t)
    known = [t for t in stamps if t is not None]
    if frames and not known:
        raise XsensTimeError(
            "the Xbus log has no UtcTime and no SampleTimeFine to place it: give start_ns"
        )
    out: list[XbusMessage] = []
    last = known[0] if known else 0
    for frame, t in zip(frames, stamps, strict=True):
        last = t if t is not None else last
        out.append(XbusMessage(host_ns=last, sensor_ns=last, frame=frame))
    return out
