"""Decode throughput, ours against ``velodyne_decoder`` on the same packets (side by side)."""

from __future__ import annotations

import time

from drivers.messages import LidarPacket
from drivers.velodyne.decoder import VelodyneDecoder
from drivers.velodyne.synthetic import synthetic_packets

ROTATION_PACKETS = 75
"""About one VLP-16 rotation at 600 rpm (754 packets/s / 10 Hz)."""


def _best_rate(n_packets: int, run: object, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()  # type: ignore[operator]
        best = min(best, time.perf_counter() - start)
    return n_packets / best


def bench_decode(
    n_packets: int = 10000,
    *,
    batch_sizes: tuple[int, ...] = (1, ROTATION_PACKETS, 1000),
    model: str = "VLP-16",
    repeats: int = 3,
) -> dict:
    """Decode ``n_packets`` synthetic packets in batches of each size, with our decoder and
    with ``velodyne_decoder`` where importable (``ScanDecoder`` over a ``PacketVector`` built
    from the same bytes, building included, as a caller holding raw packets pays it).

    Returns ``{"n_packets", "model", "points", "ours_pps": {batch: packets/s},
    "velodyne_decoder_pps": {batch: packets/s} or None, "velodyne_decoder_version"}``; the best
    of ``repeats`` runs; prints nothing.
    """
    raw, stamps = synthetic_packets(n_packets, model=model, seed=1)
    packets = [
        LidarPacket(host_ns=int(s) * 1000, sensor_ns=int(s) * 1000, data=raw[i].tobytes())
        for i, s in enumerate(stamps)
    ]
    decoder = VelodyneDecoder(model)
    points = len(decoder.decode(packets))
    result: dict = {"n_packets": n_packets, "model": model, "points": points, "ours_pps": {}}
    for batch in batch_sizes:
        batches = [packets[i : i + batch] for i in range(0, n_packets, batch)]

        def ours(batches: list = batches) -> None:
            for chunk in batches:
                decoder.decode(chunk)

        result["ours_pps"][batch] = _best_rate(n_packets, ours, repeats)
    try:
        import velodyne_decoder as vd
    except ImportError:
        result["velodyne_decoder_pps"] = None
        result["velodyne_decoder_version"] = None
        return result
    models = {"VLP-16": vd.Model.VLP16, "VLP-32C": vd.Model.VLP32C, "HDL-32E": vd.Model.HDL32E}
    reference = vd.ScanDecoder(vd.Config(model=models[model], min_range=0.4, max_range=130.0))
    result["velodyne_decoder_pps"] = {}
    result["velodyne_decoder_version"] = vd.__version__
    for batch in batch_sizes:
        batches = [packets[i : i + batch] for i in range(0, n_packets, batch)]

        def theirs(batches: list = batches) -> None:
            for chunk in batches:
                vector = vd.PacketVector(
                    [vd.VelodynePacket(p.sensor_ns * 1e-9, p.data) for p in chunk]
                )
                reference.decode(vector)

        result["velodyne_decoder_pps"][batch] = _best_rate(n_packets, theirs, repeats)
    return result
