"""The daemon's sources from ``[daemon]``: the drivers' receive threads, started, each pushing
into the daemon's intake (a RawSink).

``velodyne-udp`` (VelodyneUdpSource), ``serial:<port>`` for the GNSS (NMEA) and the IMU (Xbus),
and the camera: an OAK (``oak-drain``; none if no device answers) or a recording's frames
(``camera-recording``, for tests and demos).
"""

from __future__ import annotations

import logging
from typing import Any

from drivers.messages import RawSink
from edge.daemon.camera import RecordedCamera
from edge.daemon.config import DaemonConfig
from edge.errors import ConfigError, EdgeError
from edge.rig import Rig

log = logging.getLogger("edge.daemon")


class DaemonError(EdgeError):
    """The daemon cannot start (a source cannot be opened, the output folder is not writable)."""


def start_sources(
    dc: DaemonConfig, rig: Rig, intake: RawSink, source: str, sources: list[Any]
) -> None:
    """Start every source ``dc`` configures, appending each to ``sources`` as it starts (so a
    failure part way leaves the started ones there to stop). Raises DaemonError or ConfigError
    naming ``source`` (the config file) when one cannot be opened."""
    if dc.lidar.enabled:
        from drivers.velodyne.udp import UdpSourceError, VelodyneUdpSource

        src = VelodyneUdpSource(
            intake,
            host=dc.lidar.host,
            data_port=dc.lidar.data_port,
            position_port=dc.lidar.position_port,
            rcvbuf_bytes=dc.lidar.rcvbuf_bytes,
            model=rig.lidar.model,
        )
        try:
            src.start()
        except UdpSourceError as exc:
            raise DaemonError(f"{source}: daemon.lidar: {exc}") from exc
        sources.append(src)
    if dc.gnss.port:
        from drivers.nmea import NmeaFramer, NmeaMessageFactory
        from drivers.serial_source import SerialSource

        sources.append(SerialSource(
            dc.gnss.port, dc.gnss.baud, NmeaFramer(), NmeaMessageFactory(), intake
        ))
        sources[-1].start()
    if dc.imu.port:
        from drivers.serial_source import SerialSource
        from drivers.xsens import XbusFramer, xbus_message

        sources.append(
            SerialSource(dc.imu.port, dc.imu.baud, XbusFramer(), xbus_message, intake)
        )
        sources[-1].start()
    cam = dc.camera
    if cam.source == "oak":
        from drivers.oak import open_oak_or_none

        oak = open_oak_or_none(
            intake,
            width=cam.width,
            height=cam.height,
            fps=cam.fps,
            jpeg_quality=cam.jpeg_quality,
            device_id=cam.device_id or None,
            fallback_calibration=(
                rig.camera.calibration() if rig.camera is not None else None
            ),
        )
        if oak is not None:
            sources.append(oak)
    elif cam.source == "recording":
        delay = None if cam.recording_delay_s is None else int(cam.recording_delay_s * 1e9)
        rec_cam = RecordedCamera(cam.recording, intake, delay_ns=delay)
        try:
            rec_cam.start()
        except FileNotFoundError as exc:
            raise ConfigError(f"{source}: daemon.camera.recording: {exc}") from exc
        sources.append(rec_cam)
    for src in sources:
        if hasattr(src, "wait_connected") and not src.wait_connected(1.0):
            log.warning("serial %s not open yet; it is retried in the background", src.port)

