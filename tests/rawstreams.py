"""Raw-message streams for recording and replay tests."""

from __future__ import annotations

import numpy as np

from drivers.messages import (
    CameraCalibration,
    CameraFrame,
    LidarPacket,
    NmeaSentence,
    RawMessage,
    XbusMessage,
)


def mixed_stream(seconds: float = 4.0, seed: int = 0) -> list[RawMessage]:
    """A raw stream with every message kind at roughly real rates, random payloads, host-time
    ordered, with the jittered interleaving of several driver threads."""
    rng = np.random.default_rng(seed)
    t0 = 1_780_000_000_123_456_789
    cal = CameraCalibration(
        1280, 800, 801.5, 799.25, 640.5, 400.125, (0.1, -0.02, 1e-4, 0.0, 0.003)
    )
    out: list[RawMessage] = []
    n_packets = int(seconds * 754)
    for i in range(n_packets):
        t = t0 + int(i * 1e9 / 754)
        out.append(LidarPacket(t, t - 300_000, rng.bytes(1206)))
        if i % 75 == 0:
            out.append(
                NmeaSentence(
                    t + 11, t - 5_000_000, b"$GNGGA,090000.00,*" + rng.bytes(3).hex().encode()
                )
            )
        if i % 8 == 0:
            out.append(
                XbusMessage(t + 7, t - 1000, b"\xfa\xff\x36" + rng.bytes(int(rng.integers(1, 80))))
            )
        if i % 75 == 1:
            out.append(
                CameraFrame(
                    t + 3, t - 20_000_000, rng.bytes(int(rng.integers(1000, 30000))), "jpeg", cal
                )
            )
        if i % 754 == 5:
            out.append(LidarPacket(t + 1, t, rng.bytes(512), 8308))
    out.sort(key=lambda m: m.host_ns)
    return out
