"""PoseTrack's per-sample IMU cache (edge.pose.series.Derived): a track queried rotation after
rotation gives bit for bit the poses of a fresh track with the same samples queried once, with
samples out of order and trims in between."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge.pose import PoseTrack
from edge.pose.deskew import deskew
from edge.pose.series import Derived
from edge.rig import GnssRig, ImuRig, Mount

T0 = 1_780_000_000_000_000_000
LEVER = (-0.30, 0.10, 1.60)
IMU = ImuRig((0.0, 0.0, 0.5), (1.0, -2.0, 90.0))
LIDAR = Mount((0.25, 0.0, 1.05), (0.5, -1.0, 2.0))


def _ops(seconds: float, rng: np.random.Generator) -> list[tuple]:
    """Samples as they arrive live: IMU at 100 Hz ahead of the 10 Hz GNSS, a rotation every
    100 ms, a few samples late (out of order), a trim now and then."""
    ops: list[tuple] = []
    for k in range(int(seconds * 100)):
        t = T0 + k * 10_000_000 + int(rng.integers(-200_000, 200_000))
        r = Rotation.from_euler("zyx", [np.pi / 2 + 0.3 * np.sin(k / 70), 0.02 * np.sin(k / 9),
                                        0.03 * np.cos(k / 13)])
        x, y, z, w = (r * Rotation.from_matrix(IMU.rotation())).as_quat()
        ops.append(("add_attitude", t, (w, x, y, z)))
        if 200 <= k < 300 and k % 10 == 0:  # an epoch on time, ahead of the IMU: queried
            g = T0 + k * 10_000_000 + 1_000_000  # while no IMU sample brackets it yet
            s = (g - T0) / 1e9
            ops.append(("add_fix", g, (0.1 * s**2, s, 0.01 * np.sin(s)), np.eye(2) * 1e-4, 0.02))
            ops.append(("add_heading", g, 90.0 - np.degrees(0.3 * np.sin(k / 70))))
            ops.append(("rotation", g))
        elif k % 10 == 7 and not 200 <= k < 310:  # a GNSS epoch 70 ms late
            g = T0 + (k - 7) * 10_000_000
            s = (g - T0) / 1e9
            antenna = (0.1 * s**2, s, 0.01 * np.sin(s))
            ops.append(("add_fix", g, antenna, np.eye(2) * 1e-4, 0.02))
            ops.append(("add_heading", g, 90.0 - np.degrees(0.3 * np.sin(k / 70))))
        if k % 10 == 9 and k > 30:  # a rotation ending now
            ops.append(("rotation", T0 + k * 10_000_000))
        if k % 97 == 50:
            ops.append(("trim_before", T0 + (k - 150) * 10_000_000))
    # late samples: an attitude between two earlier ones, and a heading before the newest
    for at in (len(ops) // 3, len(ops) // 2):
        kind, t, *rest = ops[at]
        while kind != "add_attitude":
            at += 1
            kind, t, *rest = ops[at]
        ops.insert(at + 5, ("add_attitude", t - 4_000_000, *rest))
    at = 2 * len(ops) // 3
    while ops[at][0] != "add_heading":
        at += 1
    ops.insert(at + 2, ("add_heading", ops[at][1] - 50_000_000, 3.0))
    return ops


def _apply(track: PoseTrack, op: tuple) -> None:
    getattr(track, op[0])(*op[1:])


def _query(track: PoseTrack, end: int, rng: np.random.Generator):
    t = np.sort(rng.integers(end - 100_000_000, end, 3000))
    xyz = rng.normal(0, 10, (len(t), 3))
    with track.causal(end):
        out = deskew(xyz, t, track, LIDAR, (int(t[0]) + int(t[-1])) // 2)
    return out, track.at(np.array([end - 50_000_000, end + 30_000_000]))  # not causal


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is b
    if hasattr(a, "__dataclass_fields__"):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, tuple):
        return all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("imu", [IMU, None])
def test_a_warm_track_gives_the_poses_of_a_fresh_one(imu) -> None:
    ops = _ops(6.0, np.random.default_rng(5))
    warm = PoseTrack(GnssRig(LEVER), imu)
    done: list[tuple] = []
    rotations = 0
    for op in ops:
        if op[0] != "rotation":
            _apply(warm, op)
            done.append(op)
            continue
        if not warm.has_fix:
            continue
        rotations += 1
        cold = PoseTrack(GnssRig(LEVER), imu)
        for d in done:
            _apply(cold, d)
        seed = int(op[1] % 1000)
        got = _query(warm, op[1], np.random.default_rng(seed))
        want = _query(cold, op[1], np.random.default_rng(seed))
        assert _same(got, want), op
    assert rotations > 40


def test_derived_keeps_a_bounded_run_and_shifts_with_the_series() -> None:
    calls: list[tuple[int, int]] = []

    def compute(a: int, b: int) -> np.ndarray:
        calls.append((a, b))
        return np.arange(a, b, dtype=float)

    d = Derived()
    assert np.array_equal(d.get(3, 8, lambda: (0, 6), compute), np.arange(3, 8))  # 6, 7 not final
    assert d.get(4, 6, lambda: (0, 6), compute).tolist() == [4, 5] and calls == [(3, 8)]
    assert d.get(4, 9, lambda: (0, 9), compute).tolist() == [4, 5, 6, 7, 8] and calls[-1] == (6, 9)
    assert d.next_missing(12) == 9
    d.put(9, np.arange(9, 12, dtype=float))
    d.shift(2, valid_from=5)  # the series dropped 2: indices 5.. hold the old 7..
    assert d.get(5, 10, lambda: (0, 10), compute).tolist() == [7, 8, 9, 10, 11]
    assert calls[-1] == (6, 9)
    d.get(0, 300 + Derived.LIMIT, lambda: (0, 10**6), compute)
    assert d.next_missing(301 + Derived.LIMIT) == 300 + Derived.LIMIT
    assert d.next_missing(300 + 3 * Derived.LIMIT) is None  # too many: computed when asked
    d.clear()
    assert d.next_missing(5) is None
