"""``edge export REC.mcap [--points DIR] [--track F.csv] [--imu F.csv]``: decoded scans as PCD
(one file per rotation, named by its first firing's UTC ns), the GNSS track, the IMU samples."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivers import nmea, xsens
from drivers.messages import VELODYNE_DATA_PORT, LidarPacket, NmeaSentence, XbusMessage
from drivers.velodyne import ScanAssembler, VelodyneDecoder
from edge.errors import InputError
from edge.outputs.pcd import pcd_bytes
from edge.recording import iter_raw
from edge.rig import load_rig


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="decoded scans (PCD), GNSS track and IMU as files")
    p.add_argument("recording", type=Path)
    p.add_argument("--points", type=Path, help="folder for one binary PCD per rotation")
    p.add_argument("--track", type=Path, help="track.csv of every valid GNSS fix")
    p.add_argument("--imu", type=Path, help="imu.csv of every IMU sample")
    p.add_argument("--rig", type=Path, help="rig.toml (default: the one in the recording)")
    p.add_argument("--cut-angle", type=float, default=0.0, help="rotation cut azimuth (deg)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edge.pipeline.run import rig_of

    if not (args.points or args.track or args.imu):
        raise InputError("nothing to export: give --points DIR, --track F.csv and/or --imu F.csv")
    sentences: list[NmeaSentence] = []
    frames: list[XbusMessage] = []
    scans = 0
    if args.points:
        rig = load_rig(args.rig) if args.rig else rig_of(args.recording)
        decoder = VelodyneDecoder(rig.lidar.model)
        assembler = ScanAssembler(args.cut_angle)
        args.points.mkdir(parents=True, exist_ok=True)

    def write(rotation: list[LidarPacket]) -> None:
        nonlocal scans
        cloud = decoder.decode(rotation)
        if len(cloud):
            (args.points / f"{int(cloud.t_ns.min())}.pcd").write_bytes(pcd_bytes(cloud))
            scans += 1

    for msg in iter_raw(args.recording):
        if isinstance(msg, LidarPacket) and args.points and msg.port == VELODYNE_DATA_PORT:
            for rotation in assembler.push(msg):
                write(rotation)
        elif isinstance(msg, NmeaSentence) and args.track:
            sentences.append(msg)
        elif isinstance(msg, XbusMessage) and args.imu:
            frames.append(msg)
    if args.points:
        for rotation in assembler.flush():
            write(rotation)
        print(f"{scans} scans -> {args.points}")
    if args.track:
        n = nmea.write_track_csv(nmea.track_rows(sentences), args.track)
        print(f"{n} fixes -> {args.track}")
    if args.imu:
        n = xsens.write_imu_csv(xsens.imu_rows(frames), args.imu)
        print(f"{n} IMU samples -> {args.imu}")
    return 0
