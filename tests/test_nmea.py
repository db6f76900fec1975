"""NMEA 0183: writing, parsing, framing over interleaved binary, time, and the track from real
receiver logs (../shared/testdata)."""

from __future__ import annotations

import csv
import datetime as dt
import itertools
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pynmeagps import NMEAReader

from drivers.messages import NmeaSentence
from drivers.nmea import (
    DEFAULT_UERE_M,
    NS_PER_DAY,
    TRACK_CSV_COLUMNS,
    FixQuality,
    Gga,
    GnssEpochs,
    Gsa,
    Gst,
    Hdt,
    NmeaClock,
    NmeaError,
    NmeaFramer,
    NmeaMessageFactory,
    NmeaTimeError,
    Rmc,
    Ths,
    Vtg,
    Zda,
    checksum,
    crc24q,
    format_sentence,
    parse,
    read_nmea_log,
    read_records,
    track_rows,
    write_track_csv,
)

RTK_LOG = "nmea-rtk.log"
SKYTRAQ_LOG = "skytraq-PX1172RH_DS.log"


def _valid_gga_lines(path: Path) -> list[bytes]:
    """GGA lines of a log with a position and a non-zero quality (independent of the driver)."""
    out = []
    for line in path.read_bytes().splitlines():
        fields = line.split(b",")
        if len(fields) > 6 and fields[0][3:6] == b"GGA" and fields[2] and fields[6] != b"0":
            out.append(line)
    return out


def _ubx(cls: int, mid: int, payload: bytes) -> bytes:
    body = bytes((cls, mid)) + struct.pack("<H", len(payload)) + payload
    a = b = 0
    for byte in body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return b"\xb5\x62" + body + bytes((a, b))


def _rtcm3(payload: bytes) -> bytes:
    head = bytes((0xD3, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return head + crc24q(head).to_bytes(3, "big")


# --------------------------------------------------------------------------- writing


@given(
    st.text(
        alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$*!"),
        max_size=70,
    )
)
@settings(max_examples=300, derandomize=True, deadline=None)
def test_format_sentence_checksum_matches_pynmeagps(fields: str) -> None:
    sentence = format_sentence("GPQQQ," + fields)
    assert sentence.startswith(b"$GPQQQ,") and sentence.endswith(b"\r\n")
    # pynmeagps validates the checksum itself and raises on a mismatch (QQQ: a type it does not
    # know, so it checks the checksum without typing the fields).
    NMEAReader.parse(sentence, validate=1)
    assert int(sentence[-4:-2], 16) == checksum(sentence[1:-5])


def test_format_sentence_known_checksum() -> None:
    # Real sentences from the SkyTraq log.
    assert format_sentence("GNTHS,244.28,A") == b"$GNTHS,244.28,A*11\r\n"
    assert format_sentence("GNHDT,244.28,T") == b"$GNHDT,244.28,T*13\r\n"


# --------------------------------------------------------------------------- parsing


def test_parse_gga_fields_and_ellipsoidal_height() -> None:
    rec = parse(
        b"$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442,M,"
        b"6.6,0133*6A"
    )
    assert isinstance(rec, Gga)
    assert rec.talker == "GN"
    assert rec.tod_ns == ((13 * 60 + 28) * 60 + 19) * 10**9 + 600_000_000
    assert rec.lat_deg == pytest.approx(41 + 34.49795459 / 60, abs=1e-9)
    assert rec.lon_deg == pytest.approx(-(93 + 45.03431408 / 60), abs=1e-9)
    assert rec.height_m == pytest.approx(278.161 - 31.442, abs=1e-9)
    assert rec.quality is FixQuality.DGPS
    assert (rec.n_sats, rec.hdop, rec.diff_age_s) == (10, 0.9, 6.6)


@pytest.mark.parametrize(
    ("code", "quality"),
    [
        (0, FixQuality.INVALID),
        (1, FixQuality.SINGLE),
        (2, FixQuality.DGPS),
        (4, FixQuality.RTK_FIXED),
        (5, FixQuality.RTK_FLOAT),
        (6, FixQuality.DEAD_RECKONING),
    ],
)
def test_gga_quality_mapping_follows_nmea(code: int, quality: FixQuality) -> None:
    rec = parse(
        format_sentence(f"GPGGA,120000.00,4404.12,N,12118.84,W,{code},8,1.1,10.0,M,2.0,M,,")
    )
    assert isinstance(rec, Gga) and rec.quality is quality


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "GB"])
def test_any_talker(talker: str) -> None:
    rec = parse(format_sentence(f"{talker}HDT,12.5,T"))
    assert isinstance(rec, Hdt) and rec.talker == talker and rec.heading_deg == 12.5


def test_parse_every_supported_type() -> None:
    rmc = parse(b"$GNRMC,003832.000,A,4404.1271062,N,12118.8438377,W,000.0,171.0,290322,,,F,V*10")
    assert isinstance(rmc, Rmc)
    assert rmc.date == dt.date(2022, 3, 29) and rmc.valid and rmc.course_deg == 171.0
    gst = parse(format_sentence("GPGST,172814.0,0.006,0.023,0.020,273.6,0.021,0.019,0.031"))
    assert isinstance(gst, Gst)
    assert (gst.rms_m, gst.semi_major_m, gst.semi_minor_m, gst.orientation_deg) == (
        0.006,
        0.023,
        0.02,
        273.6,
    )
    assert (gst.sigma_lat_m, gst.sigma_lon_m, gst.sigma_alt_m) == (0.021, 0.019, 0.031)
    ths = parse(b"$GNTHS,244.28,A*11")
    assert isinstance(ths, Ths) and ths.heading_deg == 244.28 and ths.valid
    invalid_ths = parse(format_sentence("GNTHS,244.28,V"))
    assert isinstance(invalid_ths, Ths) and not invalid_ths.valid
    vtg = parse(b"$GNVTG,171.0,T,,M,000.0,N,000.0,K,D*11")
    assert isinstance(vtg, Vtg) and vtg.course_true_deg == 171.0 and vtg.speed_mps == 0.0
    gsa = parse(b"$GNGSA,A,3,05,12,25,29,,,,,,,,,1.7,0.8,1.6,1*32")
    assert isinstance(gsa, Gsa)
    assert gsa.satellites == (5, 12, 25, 29) and (gsa.pdop, gsa.hdop, gsa.vdop) == (1.7, 0.8, 1.6)
    zda = parse(b"$GNZDA,003832.000,29,03,2022,00,00*48")
    assert isinstance(zda, Zda) and zda.date == dt.date(2022, 3, 29)
    assert zda.tod_ns == (38 * 60 + 32) * 10**9


def test_unused_and_proprietary_sentences_are_none() -> None:
    assert parse(b"$GNGLL,4404.1271062,N,12118.8438377,W,003832.000,A,D*50") is None
    assert parse(b"$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D") is None


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (b"$GNTHS,244.28,A*12", "checksum"),
        (b"$GNTHS,244.28,A", "no_checksum"),
        (b"GNTHS,244.28,A*11", "malformed"),
        (b"$gnths,244.28,A*31", "malformed"),
        (b"$GNTHS,244.28,A*1", "malformed"),
    ],
)
def test_invalid_sentences_raise_typed_errors(raw: bytes, reason: str) -> None:
    with pytest.raises(NmeaError) as info:
        parse(raw)
    assert info.value.reason == reason


def test_factory_counts_bad_checksum_and_still_stamps() -> None:
    factory = NmeaMessageFactory()
    msg = factory(b"$GNTHS,244.28,A*12", 123)
    assert msg.sensor_ns == 123 and factory.counters["checksum"] == 1


# --------------------------------------------------------------------------- time


def test_clock_dates_from_rmc_and_rolls_over_midnight() -> None:
    clock = NmeaClock()
    rmc = parse(format_sentence("GPRMC,235959.50,A,4404.12,N,12118.84,W,0.0,0.0,311222,,,A"))
    day = int(dt.datetime(2022, 12, 31, tzinfo=dt.UTC).timestamp()) * 10**9
    assert clock.stamp(rmc, host_ns=0) == day + 86_399_500_000_000
    gga = parse(format_sentence("GPGGA,000000.10,4404.12,N,12118.84,W,4,8,1.1,10.0,M,2.0,M,,"))
    assert clock.stamp(gga, host_ns=0) == day + NS_PER_DAY + 100_000_000  # 2023-01-01
    assert clock.stamp(parse(b"$GNTHS,244.28,A*11"), host_ns=77) == 77  # no time: host stamp


def test_clock_without_date_uses_nearest_host_day() -> None:
    clock = NmeaClock()
    host = int(dt.datetime(2024, 6, 2, 0, 0, 1, tzinfo=dt.UTC).timestamp()) * 10**9
    gga = parse(format_sentence("GPGGA,235959.00,4404.12,N,12118.84,W,1,8,1.1,10.0,M,2.0,M,,"))
    assert clock.stamp(gga, host_ns=host) == host - 2 * 10**9  # the day before, 2 s earlier


def test_log_without_date_needs_one() -> None:
    body = format_sentence("GPGGA,120000.00,4404.12,N,12118.84,W,1,8,1.1,10.0,M,2.0,M,,")
    with pytest.raises(NmeaTimeError):
        read_nmea_log(body)
    sentences = read_nmea_log(body, date=dt.date(2021, 5, 4))
    expected = int(dt.datetime(2021, 5, 4, 12, tzinfo=dt.UTC).timestamp()) * 10**9
    assert sentences[0].sensor_ns == expected == sentences[0].host_ns


# --------------------------------------------------------------------------- real logs


def test_rtk_log_every_valid_gga_is_a_track_row(testdata: Path) -> None:
    path = testdata / RTK_LOG
    framer = NmeaFramer()
    sentences = read_nmea_log(path, framer=framer)
    assert framer.counters["comment"] == 9  # the gpsd header lines
    epochs = GnssEpochs()
    rows = list(track_rows(sentences, epochs))
    ggas = _valid_gga_lines(path)
    assert len(rows) == len(ggas) == 122
    for row, line in zip(rows, ggas, strict=True):
        expected = parse(line)
        assert isinstance(expected, Gga)
        assert (row.latitude, row.longitude, row.height_m) == (
            expected.lat_deg,
            expected.lon_deg,
            expected.height_m,
        )
        assert row.fix_quality == expected.quality
        assert row.sigma_source == "HDOP"  # the Trimble log has no GST
    qualities = {row.fix_quality for row in rows}
    assert qualities == {FixQuality.DGPS, FixQuality.RTK_FIXED}
    first = rows[0]
    assert (
        first.t_ns
        == int(dt.datetime(2020, 3, 18, 13, 28, 19, 600000, dt.UTC).timestamp() * 1e6) * 1000
    )
    assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(rows))
    # The HDOP fallback for RTK fixed is centimetric, for DGPS decimetric.
    fixed = next(r for r in rows if r.fix_quality == FixQuality.RTK_FIXED)
    assert fixed.sigma_lat_m == pytest.approx(
        fixed.hdop * DEFAULT_UERE_M[FixQuality.RTK_FIXED] / math.sqrt(2)
    )


def test_skytraq_log_has_heading_and_rtk_float(testdata: Path) -> None:
    path = testdata / SKYTRAQ_LOG
    framer = NmeaFramer()
    rows = list(track_rows(read_nmea_log(path, framer=framer)))
    assert framer.counters["non_nmea"] == 3  # gpsd JSON lines
    assert len(rows) == len(_valid_gga_lines(path)) == 9
    assert all(r.fix_quality is FixQuality.RTK_FLOAT for r in rows)
    assert all(r.heading_deg is not None and r.heading_source == "HDT" for r in rows)
    assert rows[0].heading_deg == 244.28 and rows[1].heading_deg == 244.65
    # The VDOP of the epoch's GSA gives the vertical fallback sigma.
    uere = DEFAULT_UERE_M[FixQuality.RTK_FLOAT]
    assert rows[0].sigma_height_m == pytest.approx(1.6 * uere)
    day = int(dt.datetime(2022, 3, 29, tzinfo=dt.UTC).timestamp()) * 10**9
    assert rows[0].t_ns == day + (38 * 60 + 32) * 10**9


def test_thsonly_heading_and_gst_sigmas() -> None:
    lines = [
        format_sentence("GPGGA,120000.00,4404.12,N,12118.84,W,4,12,0.7,10.0,M,2.0,M,1.0,0001"),
        format_sentence("GPGST,120000.00,0.01,0.02,0.01,10.0,0.015,0.012,0.03"),
        format_sentence("GPTHS,90.5,A"),
        format_sentence("GPRMC,120000.00,A,4404.12,N,12118.84,W,1.0,45.0,010124,,,R"),
        format_sentence("GPGGA,120001.00,4404.12,N,12118.84,W,4,12,0.7,10.0,M,2.0,M,1.0,0001"),
        format_sentence("GPTHS,91.0,V"),
    ]
    sentences = read_nmea_log(b"".join(lines))
    rows = list(track_rows(sentences))
    assert len(rows) == 2
    assert rows[0].sigma_source == "GST"
    assert (rows[0].sigma_lat_m, rows[0].sigma_lon_m, rows[0].sigma_height_m) == (
        0.015,
        0.012,
        0.03,
    )
    assert rows[0].heading_deg == 90.5 and rows[0].heading_source == "THS"
    assert rows[1].heading_deg is None  # THS mode V: not valid
    assert rows[1].sigma_source == "HDOP"


def test_binary_interleaving_loses_no_sentence(testdata: Path) -> None:
    raw = (testdata / SKYTRAQ_LOG).read_bytes()
    lines = raw.splitlines(keepends=True)
    ubx = _ubx(0x01, 0x07, bytes(range(92)))  # NAV-PVT sized, with '$' and '\n' inside
    rtcm = _rtcm3(b"\x43\x50" + b"$\n\r*" * 40)
    mixed = bytearray()
    injected = {"ubx": 0, "rtcm3": 0, "partial": 0}
    for k, line in enumerate(lines):
        if k % 7 == 3:
            mixed += ubx
            injected["ubx"] += 1
        if k % 11 == 5:
            mixed += rtcm
            injected["rtcm3"] += 1
        if k % 13 == 6:
            mixed += b"$GPGGA,0038"  # a line cut short by a binary frame
            mixed += ubx
            injected["partial"] += 1
            injected["ubx"] += 1
        mixed += line
    clean_framer, mixed_framer = NmeaFramer(), NmeaFramer()
    clean = read_nmea_log(raw, framer=clean_framer)
    # Feed in awkward pieces: every split position matters for a framer.
    pieces = [bytes(mixed[i : i + 37]) for i in range(0, len(mixed), 37)]
    got: list[bytes] = []
    for piece in pieces:
        got += mixed_framer.feed(piece)
    got += mixed_framer.flush()
    assert got == [s.sentence for s in clean]
    for reason, count in injected.items():
        assert mixed_framer.counters[reason] == count, reason
    assert list(track_rows(read_nmea_log(bytes(mixed)))) == list(track_rows(clean))


def test_read_records_reader_contract(testdata: Path) -> None:
    raw = (testdata / SKYTRAQ_LOG).read_bytes()
    framer = NmeaFramer()
    pairs = list(read_records((raw[i : i + 50] for i in range(0, len(raw), 50)), framer))
    assert [r for r, _ in pairs] == [s.sentence for s in read_nmea_log(raw)]
    kinds = {type(p).__name__ for _, p in pairs}
    assert kinds == {"Gga", "Gsa", "Rmc", "Vtg", "Zda", "Ths", "Hdt", "NoneType"}
    assert sum(1 for _, p in pairs if p is None) == framer.counters["sentences"] - sum(
        1 for _, p in pairs if p is not None
    )


def test_framer_counts_skips_by_reason() -> None:
    framer = NmeaFramer()
    good = format_sentence("GNHDT,1.0,T")
    data = (
        b"# a gpsd comment\n"
        + b'{"class":"VERSION"}\r\n'
        + b"$GNHDT,1.0,T*00\r\n"
        + b"$GNHDT,1.0,T\r\n"
        + b"$" + b"A" * 300 + b"\r\n"
        + b"\x00\x01\x02"
        + good
    )  # fmt: skip
    assert framer.feed(data) == [good.rstrip(b"\r\n")]
    c = framer.counters
    assert (c["comment"], c["non_nmea"], c["checksum"], c["no_checksum"], c["oversize"]) == (
        1,
        1,
        1,
        1,
        1,
    )
    assert c["garbage_bytes"] == 3 and c["sentences"] == 1


def test_crc24q_check_value() -> None:
    assert crc24q(b"123456789") == 0xCDE703  # the CRC-24Q catalogue check value


def test_track_csv_columns_and_empty_cells(tmp_path: Path) -> None:
    lines = [
        format_sentence("GPGGA,120000.00,4404.12,N,12118.84,W,7,12,,10.0,M,2.0,M,,"),
        format_sentence("GPRMC,120000.00,A,4404.12,N,12118.84,W,1.0,45.0,010124,,,R"),
    ]
    rows = list(track_rows(read_nmea_log(b"".join(lines))))
    path = tmp_path / "track.csv"
    assert write_track_csv(rows, path) == 1
    with path.open() as f:
        table = list(csv.reader(f))
    assert tuple(table[0]) == TRACK_CSV_COLUMNS
    cells = dict(zip(table[0], table[1], strict=True))
    assert cells["fix_quality"] == "7"
    assert cells["sigma_lat_m"] == cells["heading_deg"] == ""  # manual fix, no HDOP, no heading
    assert float(cells["height_m"]) == 12.0
    assert int(cells["t_ns"]) == int(dt.datetime(2024, 1, 1, 12, tzinfo=dt.UTC).timestamp()) * 10**9


def test_epochs_skip_invalid_fix_and_count_it() -> None:
    epochs = GnssEpochs()
    gga = parse(format_sentence("GPGGA,120000.00,,,,,0,0,,,M,,M,,"))
    assert epochs.push(gga, 5) == [] and epochs.flush() == []
    assert epochs.counters["no_fix"] == 1


def test_sentences_keep_their_bytes(testdata: Path) -> None:
    sentences = read_nmea_log(testdata / SKYTRAQ_LOG)
    assert all(isinstance(s, NmeaSentence) for s in sentences)
    assert sentences[0].sentence.startswith(b"$GPGGA,003832.000")
    assert not any(s.sentence.endswith(b"\n") for s in sentences)


def bench() -> None:
    """Prints NMEA framer + parse throughput on the real logs (not a test)."""
    import time

    shared = Path(__file__).resolve().parents[2] / "shared" / "testdata"
    raw = (shared / RTK_LOG).read_bytes() + (shared / SKYTRAQ_LOG).read_bytes()
    data = raw * 50
    t0 = time.perf_counter()
    framer = NmeaFramer()
    lines = framer.feed(data) + framer.flush()
    t1 = time.perf_counter()
    for line in lines:
        parse(line)
    t2 = time.perf_counter()
    n = len(lines)
    print(f"NmeaFramer: {len(data) / (t1 - t0) / 1e6:.1f} MB/s, {n / (t1 - t0):.0f} sentences/s")
    print(f"parse: {n / (t2 - t1):.0f} sentences/s ({(t2 - t1) / n * 1e6:.1f} us each)")


if __name__ == "__main__":
    bench()


def _cycle(second: int, heading: float) -> list[bytes]:
    t = f"1200{second:02d}.00"
    return [
        format_sentence(f"GPGGA,{t},4404.12,N,12118.84,W,4,12,0.7,10.0,M,2.0,M,1.0,0001"),
        format_sentence(f"GPGST,{t},0.01,0.02,0.01,10.0,0.015,0.012,0.03"),
        format_sentence(f"GPRMC,{t},A,4404.12,N,12118.84,W,1.0,45.0,010124,,,R"),
        format_sentence(f"GPHDT,{heading},T"),
    ]


def test_epoch_completes_on_the_last_sentence_of_a_repeated_cycle() -> None:
    cycles = [_cycle(s, 90.0 + s) for s in range(3)]
    epochs = GnssEpochs()
    out: list[list] = []
    for cycle in cycles:
        for msg in read_nmea_log(b"".join(cycle)):
            out.append(epochs.push(parse(msg.sentence), msg.sensor_ns))
    # the first epoch is complete only when the second starts (its cycle is not known yet);
    # the second and third as soon as their HDT (the cycle's last kind) arrives
    emitted_at = [i for i, done in enumerate(out) if done]
    assert emitted_at == [4, 7, 11]
    # a repeat of the completed epoch's sentence is counted, not used
    assert epochs.push(parse(cycles[2][1]), 0) == []
    assert epochs.counters["after_complete"] == 1
    assert epochs.flush() == []
    early = [s for done in out for s in done]
    batch = list(track_rows(read_nmea_log(b"".join(b"".join(c) for c in cycles))))
    assert early == batch
    assert [s.heading_deg for s in early] == [90.0, 91.0, 92.0]
