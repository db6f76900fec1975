"""The synthetic forest: determinism, the shapes the issue asks for, and their invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.sim.scene import BREAST_HEIGHT_M, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(7)


def _digest(sc) -> np.ndarray:
    return np.array([[s.tree_id, *s.base_enu, s.dbh_cm, s.height_m, s.lean_rad] for s in sc.stems])


def test_same_seed_same_forest_other_seed_other_forest():
    a, b, c = make_scene(3), make_scene(3), make_scene(4)
    np.testing.assert_array_equal(_digest(a), _digest(b))
    assert len(a.shrubs) == len(b.shrubs) and len(a.logs) == len(b.logs)
    assert _digest(a).shape == _digest(c).shape
    assert not np.allclose(_digest(a)[:, 1:3], _digest(c)[:, 1:3])


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**40), n=st.integers(5, 60))
def test_dbh_is_girth_over_pi_and_within_range(seed, n):
    sc = make_scene(seed, n_trees=n)
    assert len(sc.stems) == n
    for s in sc.stems:
        assert 10.0 <= s.dbh_cm <= 70.0
        assert s.girth_m(BREAST_HEIGHT_M) / np.pi * 100 == pytest.approx(s.dbh_cm, rel=1e-6)
        assert 0.0 <= np.rad2deg(s.lean_rad) <= 5.0 + 1e-9
        assert s.height_m > s.crown_base_m > BREAST_HEIGHT_M


def test_minimum_spacing_and_clear_lanes(scene):
    xy = np.array([s.base_enu[:2] for s in scene.stems])
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    d[np.diag_indices(len(xy))] = np.inf
    assert d.min() >= 2.5
    lane_gap = np.min(np.abs(xy[:, 1, None] - np.array(scene.lanes_north_m)), axis=1)
    assert lane_gap.min() > scene.corridor_half_width_m
    e0, e1, n0, n1 = scene.bounds
    assert np.all((xy[:, 0] >= e0) & (xy[:, 0] <= e1) & (xy[:, 1] >= n0) & (xy[:, 1] <= n1))


def test_stems_are_not_circular_and_swell_at_the_base(scene):
    th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ratios = []
    for s in scene.stems:
        r = s.radius(th, np.full_like(th, BREAST_HEIGHT_M))
        ratios.append(r.max() / r.min())
        base = s.radius(th, np.zeros_like(th)).mean()
        assert base > r.mean()  # buttress swell
        assert s.radius(th, np.full_like(th, s.height_m + 1)).max() == 0.0  # nothing above top
        assert np.all(s.max_radius(np.array([0.0, 1.3, 5.0])) >= [
            s.radius(th, np.full_like(th, h)).max() for h in (0.0, 1.3, 5.0)])
    assert np.median(ratios) > 1.05  # out of round, as real stems are


def test_undergrowth_reaches_breast_height_and_logs_lie_on_the_ground(scene):
    tops = np.array([sh.center_enu[2] + sh.height_m / 2
                     - scene.terrain.height(sh.center_enu[0], sh.center_enu[1])
                     for sh in scene.shrubs])
    assert (tops > BREAST_HEIGHT_M).sum() >= 5
    assert len(scene.logs) >= 1
    for lg in scene.logs:
        for p in (lg.p0_enu, lg.p1_enu):
            assert p[2] - scene.terrain.height(p[0], p[1]) == pytest.approx(lg.radius_m)


def test_terrain_normal_is_the_unit_gradient_normal(scene):
    t = scene.terrain
    e, n = np.meshgrid(np.linspace(-30, 30, 7), np.linspace(-20, 20, 5))
    nrm = t.normal(e, n)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0)
    h = 1e-4
    ge = (t.height(e + h, n) - t.height(e - h, n)) / (2 * h)
    np.testing.assert_allclose(-nrm[..., 0] / nrm[..., 2], ge, atol=1e-6)
    z, ge2, _ = t.height_and_gradient(e, n)
    np.testing.assert_allclose(z, t.height(e, n))
    np.testing.assert_allclose(ge2, ge, atol=1e-6)
    assert t.height(np.array(0.0), np.array(0.0)) == pytest.approx(0.0, abs=1e-12)
