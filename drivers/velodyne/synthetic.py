"""Synthetic but well-formed Velodyne data packets (a spinning sensor with random returns), for
tests and benchmarks."""

from __future__ import annotations

import numpy as np

from drivers.velodyne.calibration import (
    BLOCKS_PER_PACKET,
    CHANNELS_PER_BLOCK,
    RETURN_DUAL,
    RETURN_STRONGEST,
    table_for,
)
from drivers.velodyne.encoder import HOUR_US, encode_data_packets


def synthetic_packets(
    n_packets: int,
    *,
    model: str = "VLP-16",
    return_mode: int = RETURN_STRONGEST,
    rpm: float = 600.0,
    seed: int = 0,
    start_us: int = 1_000_000,
    start_azimuth_deg: float | None = None,
    empty_fraction: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """``n_packets`` packets of ``model`` turning at ``rpm``: returns the (P, 1206) uint8 packets
    and their stamps (P,) int64 microseconds past the hour (wrapping at the hour).

    Azimuths advance with the firing time as the sensor's would; distances are uniform over the
    raw range with ``empty_fraction`` of them zero (no return); in dual-return mode 30 % of the
    pairs repeat the strongest return as the last one, as a single-echo target does.
    """
    rng = np.random.default_rng(seed)
    table = table_for(model)
    dual = return_mode == RETURN_DUAL
    groups = BLOCKS_PER_PACKET // 2 if dual else BLOCKS_PER_PACKET
    start = rng.uniform(0.0, 360.0) if start_azimuth_deg is None else start_azimuth_deg
    deg_per_us = rpm * 360.0 / 60.0 / 1e6
    group_time_us = np.arange(n_packets * groups) * table.block_us
    azimuth = np.floor(((start + group_time_us * deg_per_us) % 360.0) * 100.0).astype(np.uint16)
    azimuth = azimuth.reshape(n_packets, groups)
    if dual:
        azimuth = np.repeat(azimuth, 2, axis=1)
    shape = (n_packets, BLOCKS_PER_PACKET, CHANNELS_PER_BLOCK)
    distance = rng.integers(1, 65536, shape).astype(np.uint16)
    distance[rng.random(shape) < empty_fraction] = 0
    if dual:
        single_echo = rng.random((n_packets, BLOCKS_PER_PACKET // 2, CHANNELS_PER_BLOCK)) < 0.3
        last = distance[:, 0::2, :]
        last[single_echo] = distance[:, 1::2, :][single_echo]
        distance[:, 0::2, :] = last
    reflectivity = rng.integers(0, 256, shape).astype(np.uint8)
    period_us = groups * table.block_us
    stamps = (start_us + np.round(np.arange(n_packets) * period_us).astype(np.int64)) % HOUR_US
    packets = encode_data_packets(
        azimuth,
        distance,
        reflectivity,
        stamps.astype(np.uint32),
        return_mode=return_mode,
        product_id=table.product_id,
    )
    return packets, stamps
