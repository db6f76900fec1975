"""edge import and edge export over real logs and real files (pcap, NMEA, Xbus, images)."""

from __future__ import annotations

import csv
import io

import dpkt
import numpy as np
import pynmeagps
import pytest
from PIL import Image

from drivers import xsens
from drivers.messages import CameraFrame, LidarPacket, XbusMessage
from drivers.velodyne import VelodyneDecoder
from drivers.velodyne.encoder import encode_data_packets
from edge.cli.main import main
from edge.outputs.pcd import read_pcd
from edge.recording import iter_raw

RIG = """
[lidar]
model = "VLP-16"
xyz = [0.25, 0.0, 1.05]
rpy_deg = [0.0, 0.0, 0.0]

[camera]
width = 64
height = 40
fx = 50.0
fy = 50.0
cx = 32.0
cy = 20.0
xyz = [0.30, 0.0, 0.90]
rpy_deg = [-90.0, 0.0, -90.0]
"""
T0 = 1_780_000_000_000_000_000


def valid_gga_count(path) -> tuple[int, int]:
    """(valid GGA fixes, epochs with a heading) by pynmeagps, independently of edge."""
    fixes = headings = 0
    for line in path.read_bytes().splitlines():
        if not line.startswith(b"$"):
            continue
        try:
            msg = pynmeagps.NMEAReader.parse(line.strip())
        except Exception:
            continue
        if msg.msgID == "GGA" and msg.quality and msg.lat != "":
            fixes += 1
        if msg.msgID in ("HDT", "THS"):
            headings += 1
    return fixes, headings


@pytest.mark.parametrize("log", ["nmea-rtk.log", "skytraq-PX1172RH_DS.log"])
def test_real_nmea_logs_import_and_export_a_track(testdata, tmp_path, log) -> None:
    rec = tmp_path / "rec.mcap"
    assert main(["import", "--nmea", str(testdata / log), "--out", str(rec)]) == 0
    track = tmp_path / "track.csv"
    assert main(["export", str(rec), "--track", str(track)]) == 0
    rows = list(csv.DictReader(track.open()))
    fixes, headings = valid_gga_count(testdata / log)
    assert len(rows) == fixes > 0
    with_heading = [r for r in rows if r["heading_deg"]]
    if headings:
        assert len(with_heading) >= 0.9 * len(rows)
    else:
        assert not with_heading
    t = [int(r["t_ns"]) for r in rows]
    assert t == sorted(t)


def synthetic_pcap(path, n_packets: int = 150) -> list[bytes]:
    rng = np.random.default_rng(0)
    az = (np.arange(n_packets * 12).reshape(n_packets, 12) * 20) % 36000
    dist = rng.integers(1000, 20000, (n_packets, 12, 32)).astype(np.uint16)
    refl = rng.integers(0, 255, (n_packets, 12, 32)).astype(np.uint8)
    stamps = (np.arange(n_packets) * 1327).astype(np.uint32)
    packets = [bytes(p) for p in encode_data_packets(az.astype(np.uint16), dist, refl, stamps)]
    with open(path, "wb") as f:
        writer = dpkt.pcap.Writer(f)
        for k, payload in enumerate(packets):
            udp = dpkt.udp.UDP(sport=2368, dport=2368, data=payload)
            udp.ulen = len(udp)
            ip = dpkt.ip.IP(src=b"\xc0\xa8\x01\xc9", dst=b"\xff\xff\xff\xff", p=17, data=udp)
            ip.len = len(ip)
            eth = dpkt.ethernet.Ethernet(type=dpkt.ethernet.ETH_TYPE_IP, data=ip)
            writer.writepkt(bytes(eth), ts=T0 / 1e9 + k * 0.001327)
            if k == 3:  # other traffic in between is skipped
                arp = dpkt.ethernet.Ethernet(type=dpkt.ethernet.ETH_TYPE_ARP, data=b"\x00" * 28)
                writer.writepkt(bytes(arp), ts=T0 / 1e9 + k * 0.001327)
    return packets


def test_pcap_import_then_points_export(tmp_path) -> None:
    pcap_path, rig = tmp_path / "lidar.pcap", tmp_path / "rig.toml"
    rig.write_text(RIG)
    packets = synthetic_pcap(pcap_path)
    rec = tmp_path / "rec.mcap"
    assert main(["import", "--pcap", str(pcap_path), "--rig", str(rig), "--out", str(rec)]) == 0
    back = [m for m in iter_raw(rec) if isinstance(m, LidarPacket)]
    assert [m.data for m in back] == packets
    out = tmp_path / "pcd"
    assert main(["export", str(rec), "--points", str(out)]) == 0
    files = sorted(out.glob("*.pcd"))
    total = sum(len(read_pcd(f)) for f in files)
    assert total == len(VelodyneDecoder("VLP-16").decode(back))
    first = read_pcd(files[0])
    assert first["t"].dtype == np.int64 and first["t"][0] > T0 - 3_600_000_000_000


def xbus_stream(n: int, with_utc_every: int) -> bytes:
    out = b""
    for k in range(n):
        items = [
            xsens.encode_packet_counter(k),
            xsens.encode_sample_time_fine(1000 + 100 * k),
            xsens.encode_quaternion((1.0, 0.0, 0.0, 0.0)),
        ]
        if k % with_utc_every == 0:
            items.append(xsens.encode_utc_time(T0 + k * 10_000_000))
        out += xsens.mtdata2_frame(items)
        if k == 5:
            out += b"\x13\x37garbage"
    return out


def test_xsens_stream_import_places_frames_in_time(tmp_path) -> None:
    raw = tmp_path / "imu.bin"
    raw.write_bytes(xbus_stream(50, with_utc_every=10))
    rec = tmp_path / "rec.mcap"
    assert main(["import", "--xsens", str(raw), "--out", str(rec)]) == 0
    frames = [m for m in iter_raw(rec) if isinstance(m, XbusMessage)]
    assert [m.sensor_ns for m in frames] == [T0 + k * 10_000_000 for k in range(50)]
    imu = tmp_path / "imu.csv"
    assert main(["export", str(rec), "--imu", str(imu)]) == 0
    rows = list(csv.DictReader(imu.open()))
    assert len(rows) == 50 and rows[7]["packet_counter"] == "7" and rows[0]["qw"] == "1.0"


def test_xsens_stream_without_utc_is_a_clear_error(tmp_path, capsys) -> None:
    raw = tmp_path / "imu.bin"
    stream = xbus_stream(5, with_utc_every=10**6)
    first = next(xsens.read_xbus_stream(stream))
    raw.write_bytes(stream[len(first) :])  # the only frame with a UtcTime cut off
    assert main(["import", "--xsens", str(raw), "--out", str(tmp_path / "r.mcap")]) == 2
    assert "UtcTime" in capsys.readouterr().err


def test_images_import_with_the_rig_calibration(tmp_path) -> None:
    folder, rig = tmp_path / "frames", tmp_path / "rig.toml"
    folder.mkdir()
    rig.write_text(RIG)
    for k in range(3):
        buf = io.BytesIO()
        Image.new("RGB", (64, 40), (k * 40, 100, 50)).save(buf, "JPEG")
        (folder / f"{T0 + k * 100_000_000}.jpg").write_bytes(buf.getvalue())
    (folder / "notes.txt").write_text("not a frame")
    rec = tmp_path / "rec.mcap"
    cmd = ["import", "--images", str(folder), "--rig", str(rig), "--out", str(rec)]
    assert main(cmd) == 0
    frames = [m for m in iter_raw(rec) if isinstance(m, CameraFrame)]
    assert [f.sensor_ns for f in frames] == [T0 + k * 100_000_000 for k in range(3)]
    assert frames[0].calibration is not None and frames[0].calibration.fx == 50.0


def test_import_with_nothing_is_a_usage_error(tmp_path, capsys) -> None:
    assert main(["import", "--out", str(tmp_path / "r.mcap")]) == 2
    assert "nothing to import" in capsys.readouterr().err
