"""GroundMap.heights_in_span: bit for bit the points (and their ground) that ``heights`` and the
height test select, on the grid-bounded path (many points a cell) and the plain one."""

from __future__ import annotations

import numpy as np
import pytest

from edge.perception.ground import GroundConfig, GroundMap


def _map(rng: np.random.Generator, config: GroundConfig) -> GroundMap:
    """Sloped, bumpy ground scanned in patches, with holes (cells no scan covered)."""
    gm = GroundMap(config)
    for k in range(6):
        xy = rng.uniform(-20, 20, (4000, 2)) + np.array([3.0 * k, 0.0])
        xy = xy[(np.hypot(*(xy - [5.0, 3.0]).T) > 4) & (np.abs(xy[:, 0] + 12) > 2)]  # holes
        z = 0.15 * xy[:, 0] + 0.3 * np.sin(xy[:, 1] / 3) + rng.exponential(0.2, len(xy))
        gm.add_scan(np.column_stack([xy, z]))
    return gm


def _reference(gm: GroundMap, xyz: np.ndarray, low: float, high: float):
    gz = gm.heights(xyz[:, 0], xyz[:, 1])
    h = xyz[:, 2] - gz
    keep = np.flatnonzero((h >= low) & (h <= high))
    return keep, gz[keep]


@pytest.mark.parametrize("n_points", [200, 90_000])  # the plain path, the grid-bounded one
@pytest.mark.parametrize("cell_m", [1.0, 0.7])
def test_heights_in_span_is_heights_and_the_test(n_points: int, cell_m: float) -> None:
    rng = np.random.default_rng(n_points)
    config = GroundConfig(cell_m=cell_m)
    for span in ((0.3, 2.5), (1.0, 1.6), (-0.4, 0.1)):
        # two maps: the medians each call computes (dirty cells) differ between the two ways
        ours, ref = _map(np.random.default_rng(1), config), _map(np.random.default_rng(1), config)
        xy = rng.uniform(-30, 35, (n_points, 2))  # some beyond any ground, some in the holes
        z = 0.15 * xy[:, 0] + rng.uniform(-1.0, 4.0, n_points)
        z[:50] = 0.15 * xy[:50, 0] + span[0]  # at the span's ends (to rounding)
        z[50:100] = 0.15 * xy[50:100, 0] + span[1]
        xyz = np.column_stack([xy, z])
        keep, gz = ours.heights_in_span(xyz, *span)
        want_keep, want_gz = _reference(ref, xyz, *span)
        assert keep.dtype == want_keep.dtype and np.array_equal(keep, want_keep)
        assert gz.dtype == want_gz.dtype and gz.tobytes() == want_gz.tobytes()
        assert 0 < len(keep) < n_points


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
def test_heights_in_span_of_no_points_and_of_a_non_finite_one() -> None:
    gm = _map(np.random.default_rng(2), GroundConfig())
    keep, gz = gm.heights_in_span(np.zeros((0, 3)), 0.3, 2.5)
    assert keep.shape == gz.shape == (0,)
    xyz = np.column_stack([np.linspace(-10, 10, 100), np.zeros(100), np.full(100, 1.0)])
    xyz[3] = np.nan
    keep, gz = gm.heights_in_span(xyz, 0.3, 2.5)
    want_keep, want_gz = _reference(gm, xyz, 0.3, 2.5)
    assert np.array_equal(keep, want_keep) and gz.tobytes() == want_gz.tobytes()
