"""Fuzzing of the NMEA parser and framer: random bytes, bit flips, truncations, wrong field
counts, binary garbage. No exception but ``NmeaError`` escapes ``parse``; the framer never
raises; every bad input is counted; no valid sentence is lost.

Budgets: parse 4000 + 3000 + 3000 cases, NmeaFramer 4000 + 4000 + 2000 cases.
"""

from __future__ import annotations

import itertools

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.nmea import (
    NmeaError,
    NmeaFramer,
    NmeaMessageFactory,
    format_sentence,
    parse,
    split_sentence,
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


# Real sentences (from the gpsd regression logs in ../shared/testdata), one of each kind.
REAL = [
    b"$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442,M,6.6,0133*6A",
    b"$GNRMC,132819.60,A,4134.49795459,N,09345.03431408,W,0.148,124.888,180320,11.5985,E,D*3F",
    b"$GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000*74",
    b"$GNGSA,A,3,05,12,25,29,,,,,,,,,1.7,0.8,1.6,1*32",
    b"$GNRMC,003832.000,A,4404.1271062,N,12118.8438377,W,000.0,171.0,290322,,,F,V*10",
    b"$GNVTG,171.0,T,,M,000.0,N,000.0,K,D*11",
    b"$GNZDA,003832.000,29,03,2022,00,00*48",
    b"$GNTHS,244.28,A*11",
    b"$GNHDT,244.28,T*13",
    b"$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D",
    b"$GPGSV,3,3,10,18,11,233,,06,09,052,,1*66",
    format_sentence("GPGST,172814.0,0.006,0.023,0.020,273.6,0.023,0.020,0.031").rstrip(),
]
SKIP_REASONS = (
    "checksum",
    "no_checksum",
    "malformed",
    "partial",
    "oversize",
    "comment",
    "non_nmea",
    "ubx",
    "rtcm3",
    "garbage_bytes",
)


def _parse_or_typed_error(raw: bytes) -> bool:
    """True when ``parse`` accepted ``raw``; False when it raised the documented error."""
    try:
        parse(raw)
    except NmeaError as exc:
        assert exc.reason in ("checksum", "no_checksum", "malformed")
        return False
    return True


# --------------------------------------------------------------------------- parse


@given(st.binary(max_size=160))
@fuzz(4000)
def test_parse_random_bytes(raw: bytes) -> None:
    _parse_or_typed_error(raw)


@given(
    sentence=st.sampled_from(REAL),
    position=st.integers(min_value=0),
    bit=st.integers(0, 7),
    cut=st.integers(min_value=0),
)
@fuzz(3000)
def test_parse_bit_flips_and_truncations(
    sentence: bytes, position: int, bit: int, cut: int
) -> None:
    assert _parse_or_typed_error(sentence)
    star = sentence.index(b"*")
    i = 1 + position % (star - 1)  # a byte of the body, between '$' and '*'
    flipped = bytearray(sentence)
    flipped[i] ^= 1 << bit
    try:
        parse(bytes(flipped))
        raise AssertionError(f"a flipped body bit went unnoticed: {bytes(flipped)!r}")
    except NmeaError as exc:
        printable = 0x20 <= flipped[i] <= 0x7E and flipped[i] != ord("*")
        assert exc.reason == "checksum" if printable else exc.reason in ("checksum", "malformed")
    truncated = sentence[: cut % len(sentence)]
    assert not _parse_or_typed_error(truncated)


_FIELD = st.text(alphabet="0123456789.-+NSEWAVTMKDFRPE,", max_size=14)


@given(
    kind=st.sampled_from(["GGA", "RMC", "GST", "HDT", "THS", "VTG", "GSA", "ZDA", "GLL"]),
    talker=st.sampled_from(["GP", "GN", "GL", "GA", "GB", "BD"]),
    fields=st.lists(_FIELD, max_size=20),
)
@fuzz(3000)
def test_parse_checksum_valid_garbled_fields_are_counted(
    kind: str, talker: str, fields: list[str]
) -> None:
    # Wrong field counts and garbled values behind a valid checksum reach pynmeagps itself.
    raw = format_sentence(f"{talker}{kind}," + ",".join(fields)).rstrip()
    factory = NmeaMessageFactory()
    ok = _parse_or_typed_error(raw)
    msg = factory(raw, 1_000)
    assert msg.sentence == raw
    assert sum(factory.counters.values()) == (0 if ok else 1)


# --------------------------------------------------------------------------- framer


def _feed_all(framer: NmeaFramer, data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    out: list[bytes] = []
    for a, b in itertools.pairwise(points):
        out += framer.feed(data[a:b])
    return out + framer.flush()


def _is_subsequence(needles: list[bytes], haystack: list[bytes]) -> bool:
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(min_value=0), max_size=6))
@fuzz(4000)
def test_framer_random_bytes(data: bytes, cuts: list[int]) -> None:
    framer = NmeaFramer()
    out = _feed_all(framer, data, cuts)
    for line in out:
        split_sentence(line)  # framed lines have a valid checksum and address: no raise
        assert not line.endswith((b"\r", b"\n"))
    assert framer.counters["sentences"] == len(out)
    skipped = sum(framer.counters[r] for r in SKIP_REASONS)
    if not out and data.strip(b"\r\n"):
        assert skipped > 0, "bytes vanished without being counted"


@given(
    parts=st.lists(
        st.tuples(st.sampled_from(REAL), st.binary(max_size=40), st.sampled_from([b"\r\n", b"\n"])),
        min_size=1,
        max_size=8,
    ),
    cuts=st.lists(st.integers(min_value=0), max_size=8),
)
@fuzz(4000)
def test_framer_keeps_every_sentence_among_garbage(
    parts: list[tuple[bytes, bytes, bytes]], cuts: list[int]
) -> None:
    data = b"".join(sentence + end + garbage for sentence, garbage, end in parts)
    framer = NmeaFramer()
    out = _feed_all(framer, data, cuts)
    assert _is_subsequence([s for s, _, _ in parts], out)
    noisy = any(g.strip(b"\r\n") for _, g, _ in parts)
    if noisy:
        assert sum(framer.counters[r] for r in SKIP_REASONS) > 0


@given(
    picks=st.lists(st.sampled_from(REAL), min_size=2, max_size=6),
    position=st.integers(min_value=0),
    value=st.integers(0, 255),
)
@fuzz(2000)
def test_framer_one_corrupt_byte_costs_at_most_its_sentence(
    picks: list[bytes], position: int, value: int
) -> None:
    lines = [p + b"\r\n" for p in picks]
    data = bytearray(b"".join(lines))
    i = position % len(data)
    data[i] = value
    # The sentence owning byte i (its terminator included) may be lost; every other one stays.
    starts = [sum(len(x) for x in lines[:k]) for k in range(len(lines))]
    owner = max(k for k, s in enumerate(starts) if s <= i)
    framer = NmeaFramer()
    out = _feed_all(framer, bytes(data), [])
    kept = [p for k, p in enumerate(picks) if k != owner]
    assert _is_subsequence(kept, out)
    if bytes(data) != b"".join(lines):
        assert len(out) == len(picks) or sum(framer.counters[r] for r in SKIP_REASONS) > 0
