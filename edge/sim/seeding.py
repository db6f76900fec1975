"""Seeded random streams: one numpy Generator per (seed, purpose, lane).

The forest uses ``lane=None`` so every lane of one seed sees the same forest; each sensor's noise
uses the lane number so units driving different lanes of one plot are statistically independent.
"""

from __future__ import annotations

import zlib

import numpy as np

_SCENE_LANE = 0
_LANE_OFFSET = 1


def generator(seed: int, purpose: str, lane: int | None = None) -> np.random.Generator:
    """A Generator determined only by ``seed``, the ``purpose`` name and ``lane`` (None: shared by
    all lanes). Stable across runs, platforms and Python hash seeds."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    lane_code = _SCENE_LANE if lane is None else _LANE_OFFSET + int(lane)
    if lane_code < 0:
        raise ValueError(f"lane must be >= 0, got {lane}")
    key = [int(seed) & 0xFFFFFFFF, int(seed) >> 32, zlib.crc32(purpose.encode("utf-8")), lane_code]
    return np.random.default_rng(np.random.SeedSequence(key))
