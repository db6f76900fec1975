"""The simulated camera stream: places the camera on the vehicle per the rig, renders frames
with ``edge.sim.camera.CameraRenderer``, encodes them as JPEG and hands the labels to the
``LabelWriter``.

Frames are taken every 1/fps seconds; ``CameraFrame.sensor_ns`` is the middle of the exposure and
``host_ns`` adds the device's readout, encode and USB latency (about 30-40 ms, as an OAK's). The
camera pose is the vehicle pose at ``sensor_ns`` composed with the rig's [camera] mount
(optical frame: x right, y down, z forward).
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from drivers.messages import CameraCalibration, CameraFrame
from edge.sim.trajectory import Trajectory


class FrameRenderer(Protocol):
    """What renders one frame (``edge.sim.camera.CameraRenderer``)."""

    def render(self, R_site_cam: np.ndarray, t_site_cam: np.ndarray, frame_index: int): ...


class LabelSink(Protocol):
    """Where per-frame labels go (``edge.sim.labels.LabelWriter``)."""

    def add(self, t_ns: int, frame, jpeg: bytes | None = None) -> None: ...


class CameraFeed:
    """CameraFrame messages of a run, chunk by chunk."""

    def __init__(
        self,
        traj: Trajectory,
        renderer: FrameRenderer,
        calib: CameraCalibration,
        xyz_base_cam: np.ndarray,
        R_base_cam: np.ndarray,
        start_ns: int,
        duration_s: float,
        rng: np.random.Generator,
        *,
        fps: float = 10.0,
        jpeg_quality: int = 90,
        labels: LabelSink | None = None,
        encode=None,
    ) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.traj = traj
        self.renderer = renderer
        self.calib = calib
        self.xyz = np.asarray(xyz_base_cam, dtype=np.float64)
        self.R_bc = np.asarray(R_base_cam, dtype=np.float64)
        self.start_ns = int(start_ns)
        self.rng = rng
        self.period_ns = round(1e9 / fps)
        n = max(1, int(np.ceil(duration_s * 1e9 / self.period_ns)))  # epochs in [0, duration)
        phase = int(rng.integers(0, self.period_ns))
        self.t_ns = self.start_ns + phase + np.arange(n, dtype=np.int64) * self.period_ns
        self.quality = jpeg_quality
        self.labels = labels
        if encode is None:
            from edge.sim.camera import encode_jpeg

            encode = encode_jpeg
        self._encode = encode
        self.render_s = self.render_cpu_s = 0.0    # rendering and encoding (wall, CPU s)
        self.labels_s = self.labels_cpu_s = 0.0    # label writing (wall, CPU s)
        self._last_host = -1

    def pose(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(R_site_cam (3, 3), camera centre (3,) site ENU m) at t_ns."""
        ps = self.traj.sample(np.array([(t_ns - self.start_ns) * 1e-9]))
        R = ps.R[0] @ self.R_bc
        return R, ps.p[0] + ps.R[0] @ self.xyz

    def frames(self, t0_ns: int, t1_ns: int) -> list[CameraFrame]:
        """The frames whose exposure middle is in [t0, t1) ns after the start."""
        t = self.t_ns - self.start_ns
        idx = np.nonzero((t >= t0_ns) & (t < t1_ns))[0]
        out = []
        for i in idx:
            sensor = int(self.t_ns[i])
            R, c = self.pose(sensor)
            w0, c0 = time.perf_counter(), time.process_time()
            frame = self.renderer.render(R, c, int(i))
            data = self._encode(frame.rgb, self.quality)
            w1, c1 = time.perf_counter(), time.process_time()
            self.render_s += w1 - w0
            self.render_cpu_s += c1 - c0
            if self.labels is not None:
                self.labels.add(sensor, frame, data)
                self.labels_s += time.perf_counter() - w1
                self.labels_cpu_s += time.process_time() - c1
            host = sensor + 30_000_000 + int(self.rng.integers(0, 8_000_000))
            host = max(host, self._last_host + 1)
            self._last_host = host
            out.append(CameraFrame(host_ns=host, sensor_ns=sensor, data=data, format="jpeg",
                                   calibration=self.calib))
        return out
