"""Fuzzing of the Xbus framer, ``parse_frame`` and ``decode_mtdata2``: random bytes, bit flips,
truncations, wrong lengths. Only ``XsensFrameError`` escapes ``parse_frame``; the framer and
``decode_mtdata2`` never raise; every byte the framer drops and every item the decoder skips is
counted.

Budgets: XbusFramer 4000 + 4000 + 2000 cases, decode_mtdata2 4000 + 3000 + 3000 cases,
parse_frame 4000 cases (inside the first framer test).
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivers.xsens import (
    MID_MTDATA2,
    CoordFrame,
    MtData2,
    NumberFormat,
    XbusFramer,
    XsensFrameError,
    decode_mtdata2,
    encode_acceleration,
    encode_delta_q,
    encode_euler,
    encode_free_acceleration,
    encode_lat_lon,
    encode_magnetic_field,
    encode_mtdata2,
    encode_packet_counter,
    encode_quaternion,
    encode_rate_of_turn,
    encode_sample_time_fine,
    encode_status_word,
    encode_utc_time,
    encode_velocity,
    parse_frame,
    xbus_frame,
)


def fuzz(n: int) -> settings:
    """Derandomised settings for ``n`` cases (CI runs the same cases every time)."""
    return settings(
        max_examples=n,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def _item_pool(n: int = 400) -> list[tuple[int, bytes]]:
    """Valid MTData2 items of every kind, number format and frame, from a seeded generator
    (drawing them from a fixed pool keeps each fuzz case cheap)."""
    rng = np.random.default_rng(1)
    vector_encoders = [
        encode_acceleration,
        encode_free_acceleration,
        encode_rate_of_turn,
        encode_magnetic_field,
        encode_velocity,
        encode_euler,
    ]
    pool: list[tuple[int, bytes]] = []
    for k in range(n):
        fmt, frame = NumberFormat(k % 4), list(CoordFrame)[(k // 4) % 3]
        kind = k % 11
        if kind == 0:
            pool.append(encode_packet_counter(int(rng.integers(0, 2**16))))
        elif kind == 1:
            pool.append(encode_sample_time_fine(int(rng.integers(0, 2**32))))
        elif kind == 2:
            pool.append(encode_status_word(int(rng.integers(0, 2**32))))
        elif kind == 3:
            pool.append(encode_utc_time(int(rng.integers(0, 2**62))))
        elif kind == 4:
            pool.append(encode_quaternion(rng.uniform(-1, 1, 4), fmt, frame))
        elif kind == 5:
            pool.append(encode_delta_q(rng.uniform(-1, 1, 4), fmt, frame))
        elif kind == 6:
            pool.append(encode_lat_lon(*rng.uniform(-90, 90, 2), fmt))
        else:
            encoder = vector_encoders[k % len(vector_encoders)]
            pool.append(encoder(rng.uniform(-1000, 1000, 3), fmt, frame))
    return pool


ITEM = st.sampled_from(_item_pool())
PAYLOAD = st.lists(ITEM, min_size=1, max_size=6).map(encode_mtdata2)
FRAME = PAYLOAD.map(lambda p: xbus_frame(MID_MTDATA2, p))
_REASONS = ("garbage_bytes", "bad_bid", "oversize", "checksum")


def _feed_all(framer: XbusFramer, data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    out: list[bytes] = []
    for a, b in itertools.pairwise(points):
        out += framer.feed(data[a:b])
    return out + framer.flush()


def _accounted(framer: XbusFramer, frames: list[bytes]) -> int:
    return sum(map(len, frames)) + sum(framer.counters[r] for r in _REASONS)


def _fields(data: MtData2) -> dict[str, object]:
    skip = {"frames", "formats", "unknown_xdis", "skipped"}
    return {
        name: getattr(data, name)
        for name in MtData2.__dataclass_fields__
        if name not in skip and getattr(data, name) is not None
    }


# --------------------------------------------------------------------------- framer, parse_frame


@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(min_value=0), max_size=6))
@fuzz(4000)
def test_framer_and_parse_frame_on_random_bytes(data: bytes, cuts: list[int]) -> None:
    framer = XbusFramer(bid=None)
    frames = _feed_all(framer, data, cuts)
    for frame in frames:
        parse_frame(frame)  # every framed frame is valid
    assert _accounted(framer, frames) == len(data)
    try:
        parsed = parse_frame(data)
    except XsensFrameError:
        return
    # A valid whole frame: the framer must have found exactly it.
    assert frames == [data]
    assert data.endswith(parsed.payload + data[-1:])


@given(
    parts=st.lists(
        st.tuples(FRAME, st.binary(max_size=30).map(lambda g: g.replace(b"\xfa", b"\x00"))),
        min_size=1,
        max_size=6,
    ),
    lead=st.binary(max_size=30),
    cuts=st.lists(st.integers(min_value=0), max_size=8),
)
@fuzz(4000)
def test_framer_recovers_every_frame_among_garbage(
    parts: list[tuple[bytes, bytes]], lead: bytes, cuts: list[int]
) -> None:
    # ``lead`` may hold false preambles: the framer must resynchronise after it. (Garbage
    # between frames has no 0xFA: an 8-bit checksum lets one false frame in 256 through, which
    # would then hide the real frame it overlaps; that is the protocol's limit, not a bug.)
    lead = lead.replace(b"\xfa\xff", b"\xfa\x00")
    data = lead + b"".join(frame + garbage for frame, garbage in parts)
    framer = XbusFramer()
    frames = _feed_all(framer, data, cuts)
    assert frames == [frame for frame, _ in parts]
    assert _accounted(framer, frames) == len(data)


# the protocol's limit, met by earlier runs: a false frame inside a corrupted one's payload
# (at a 0xFA 0xFF it holds), and one at the corrupted frame's own preamble (a flipped length)
_FALSE_INSIDE = [
    b'\xfa\xff6\x05\x10 \x02y"\xf9',
    b'\xfa\xff6\x19\x10 \x02y"\x10 \x02y"\x10\x10\x0c\x17\xe7j3\x07\xc7\x01\x19\x0f6\x1e\x07\xff',
    b'\xfa\xff6\x1e\x10 \x02y"\x10 \x02y"\x10 \x02y"\x10\x10\x0c\x17\xe7j3\x07\xc7\x01\x19\x0f6'
    b'\x1e\x07-',
    b"\xfa\xff6J\x10 \x02\xe5\xf2 5\x0c%\x9c\xd6e\xeb\x17\xca\xfd\xec\t\x06#\x804\x10=C\xfa\xff?6F"
    b"\xb8\xbe\t\xf6\xe4\xbf~\x17/\x80; ?\xe6\xc7D\\'\xba\xea\xbf\xe1\xdb\xa4'\r%\xbc\xbf\xe5V\xb3"
    b"\x840\x80\x00?\xea\x98&\x00G\x1d6\x98",
    b'\xfa\xff6\x0f\x10\x10\x0c\x0e\x8a\xbci\x07\xc4\n\x10\x07\x0b+\x07\xaa',
]
_FALSE_AT_START = [
    b'\xfa\xff6l\xc0#\x18\xc0\x8a\xac\xf5v\xa7\x0e\xdc\xc0~FL\xd9c\xc7\n@\x80r\x0ex$\x12\xe2\x80"'
    b'\x12>\xe40\xb0\x01\x83\x0c\xdc\xce\xe2\x00+\xef\xb7\xca\x0b\xfe\x81 \x15\x10\xff\xfa\xda'
    b'\xaf\x00\x0b\xfbl\xff\xfdfm\xff\xf2\xa0\x1d \x15\x10\xff\xfa\xda\xaf\x00\x0b\xfbl\xff\xfdfm'
    b'\xff\xf2\xa0\x1d\xe0 \x04\xf4\x1c\xc5~@ \x0c\xc48\xad;\xc3\xad\x8cCD^Z/Q',
    b'\xfa\xff6\x05\x10 \x02y"\xf9',
]


@given(
    picks=st.lists(FRAME, min_size=2, max_size=5),
    position=st.integers(min_value=0),
    bit=st.integers(0, 7),
)
@example(picks=_FALSE_INSIDE, position=148, bit=3)
@example(picks=_FALSE_AT_START, position=3, bit=3)
@fuzz(2000)
def test_framer_one_bit_flip_costs_at_most_its_frame(
    picks: list[bytes], position: int, bit: int
) -> None:
    data = bytearray(b"".join(picks))
    i = position % len(data)
    data[i] ^= 1 << bit
    starts = list(itertools.accumulate(len(p) for p in picks[:-1]))
    owner = sum(1 for s in starts if s <= i)
    framer = XbusFramer()
    frames = _feed_all(framer, bytes(data), [])
    # A flipped bit always breaks the owner's 8-bit checksum (or its preamble, bus id or length),
    # so the owner is dropped and every other frame comes through. The protocol's limit: a false
    # frame starting inside the owner's bytes (at its own preamble with a flipped length, or at a
    # 0xFA 0xFF in its payload) passes the checksum by chance (1 in 256) and may swallow the
    # start of the frames after it.
    ends = [*starts, len(data)]
    spans = list(zip([0, *starts], ends, strict=True))
    false = [f for f in frames if f not in picks]
    lost_until = spans[owner][1]
    if false:
        assert len(false) == 1
        at = bytes(data).find(false[0], spans[owner][0])
        assert spans[owner][0] <= at < spans[owner][1]
        lost_until = at + len(false[0])
    kept = [p for k, p in enumerate(picks)
            if k != owner and not (k > owner and spans[k][0] < lost_until)]
    assert [f for f in frames if f in picks] == kept
    assert _accounted(framer, frames) == len(data)


# --------------------------------------------------------------------------- decode_mtdata2


def _walk(payload: bytes) -> tuple[int, int]:
    """(number of whole items, end of the last whole item) of an MTData2 payload, found
    independently of the driver."""
    i = n = 0
    while i + 3 <= len(payload) and i + 3 + payload[i + 2] <= len(payload):
        n, i = n + 1, i + 3 + payload[i + 2]
    return n, i


@given(st.binary(max_size=300))
@fuzz(4000)
def test_decode_random_payloads(payload: bytes) -> None:
    data = decode_mtdata2(payload)
    items, end = _walk(payload)
    assert data.skipped.get("truncated", 0) == int(end < len(payload))
    skipped_items = sum(v for k, v in data.skipped.items() if k != "truncated")
    assert skipped_items <= items
    if not _fields(data):
        assert skipped_items == items  # nothing decoded: every item is counted as skipped


@given(payload=PAYLOAD, cut=st.integers(min_value=0))
@fuzz(3000)
def test_decode_truncations_cost_only_the_cut_item(payload: bytes, cut: int) -> None:
    assert decode_mtdata2(payload).skipped == {}
    k = cut % (len(payload) + 1)
    part = decode_mtdata2(payload[:k])
    _, end = _walk(payload[:k])
    whole = decode_mtdata2(payload[:end])
    assert part.skipped == ({"truncated": 1} if end < k else {})
    assert _fields(part) == _fields(whole)
    assert (part.frames, part.formats) == (whole.frames, whole.formats)


@given(payload=PAYLOAD, position=st.integers(min_value=0), value=st.integers(0, 255))
@fuzz(3000)
def test_decode_corrupt_bytes_and_wrong_lengths(payload: bytes, position: int, value: int) -> None:
    corrupt = bytearray(payload)
    corrupt[position % len(corrupt)] = value
    data = decode_mtdata2(bytes(corrupt))
    items, end = _walk(bytes(corrupt))
    assert data.skipped.get("truncated", 0) == int(end < len(corrupt))
    assert sum(data.skipped.values()) <= items + 1
