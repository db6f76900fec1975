"""LiDAR-only stem finding on point sets with the geometry a ray caster gives."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from edge.kasa import kasa_circle
from edge.perception.ground import GroundMap
from edge.perception.lidar_stems import LidarStemConfig, find_stems

SENSOR = np.array([0.0, 0.0, 1.0])


def ground(e, n):
    return 0.05 * e + 0.1 * np.sin(n / 4)


def visible_arc(rng, centre, radius, heights, noise=0.02, step_deg=0.4):
    """Points on the near side of a vertical circular stem seen from SENSOR."""
    out = []
    view = np.arctan2(SENSOR[1] - centre[1], SENSOR[0] - centre[0])
    d = np.hypot(*(centre[:2] - SENSOR[:2]))
    half = np.arccos(min(radius / d, 1.0))  # tangent points
    n = max(int(np.degrees(2 * half * radius / d) / step_deg), 3)
    for z in heights:
        a = view + rng.uniform(-half, half, n)
        p = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)
        ray = p - SENSOR[:2]
        p += ray / np.linalg.norm(ray, axis=1)[:, None] * rng.normal(0, noise, (n, 1))
        out.append(np.column_stack([p, np.full(n, ground(*centre[:2]) + z)]))
    return np.concatenate(out)


def scene(seed=0):
    rng = np.random.default_rng(seed)
    stems = []
    while len(stems) < 25:
        c = rng.uniform([-12, -12], [12, 12])
        if np.hypot(*c) < 1.5 or any(np.hypot(*(c - s[0])) < 1.5 for s in stems):
            continue
        stems.append((c, rng.uniform(0.05, 0.35)))
    pts = [
        visible_arc(rng, c, r, np.arange(0.4, 2.4, 0.12) + rng.uniform(0, 0.1)) for c, r in stems
    ]
    # ground and leafy undergrowth reaching above breast height
    g = rng.uniform(-14, 14, (30000, 2))
    pts.append(np.column_stack([g, ground(*g.T) + rng.normal(0, 0.02, len(g))]))
    shrubs = []
    while len(shrubs) < 12:
        c = rng.uniform([-12, -12], [12, 12])
        if any(np.hypot(*(c - s[0])) < 1.0 for s in stems):
            continue  # undergrowth touching a stem merges with it: not what this test is about
        blob = c + rng.normal(0, 0.35, (400, 2))
        z = ground(*blob.T) + rng.uniform(0.2, 1.8, 400)
        pts.append(np.column_stack([blob, z]))
        shrubs.append(c)
    xyz = np.concatenate(pts)
    return xyz, stems


def test_kasa_recovers_a_full_circle() -> None:
    a = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    cx, cy, r, rms = kasa_circle(np.stack([3 + 0.2 * np.cos(a), -1 + 0.2 * np.sin(a)], 1))
    assert (cx, cy, r) == pytest.approx((3, -1, 0.2), abs=1e-9) and rms < 1e-9
    # a 60 deg arc, 2 mm noise: the algebraic fit of a partial arc, near the true circle
    rng = np.random.default_rng(3)
    a = np.linspace(0.5, 0.5 + np.pi / 3, 30)
    xy = np.stack([10 + 0.15 * np.cos(a), 20 + 0.15 * np.sin(a)], 1) + rng.normal(0, 0.002, (30, 2))
    cx, cy, r, rms = kasa_circle(xy)
    assert (cx, cy, r) == pytest.approx((10, 20, 0.15), abs=0.02) and rms < 0.004
    # points on a line (a wall, a log seen end-on) have no circle: an infinite radius
    line = np.stack([np.linspace(0, 1, 20), 0.5 * np.linspace(0, 1, 20)], 1)
    assert kasa_circle(line)[2] == float("inf")


def test_ground_map_follows_the_terrain_under_clutter() -> None:
    xyz, _ = scene()
    gm = GroundMap()
    gm.add_scan(xyz)
    for e, n in [(-5.3, 2.2), (7.7, -9.1), (0.4, 0.4)]:
        assert gm.height(e, n) == pytest.approx(ground(e, n), abs=0.06)
    assert gm.height(100.0, 100.0) is None


def test_finds_stems_and_rejects_undergrowth() -> None:
    """Over ten scenes: recall of stems within 6 m >= 0.95 (the LiDAR-only target) and
    precision >= 0.97 (the inventory target), with leafy undergrowth up to 1.8 m present."""
    hits = near = reported = false = 0
    rejections: Counter[str] = Counter()
    for seed in range(10):
        xyz, stems = scene(seed)
        gm = GroundMap()
        gm.add_scan(xyz)
        gz = gm.heights(xyz[:, 0], xyz[:, 1])
        sensors = np.broadcast_to(SENSOR, xyz.shape)
        found = find_stems(xyz, sensors, gz, LidarStemConfig(), rejections)
        centres = np.array([(f.east_m, f.north_m) for f in found])
        truth = np.array([c for c, _ in stems])
        for c, r in stems:
            if np.hypot(*(c - SENSOR[:2])) <= 6.0:
                near += 1
                hits += bool(np.any(np.hypot(*(centres - c).T) < max(r, 0.1)))
        reported += len(found)
        false += sum(np.min(np.hypot(*(truth - (f.east_m, f.north_m)).T)) > 0.4 for f in found)
        for f in found:  # each candidate carries its column, including the breast-height band
            assert np.any(np.abs(xyz[f.index, 2] - f.ground_z - 1.3) < 0.1)
    assert hits / near >= 0.95
    assert 1 - false / reported >= 0.97
    assert rejections["not_an_arc"] + rejections["not_a_column"] > 0


def test_the_grid_components_are_those_of_every_linked_pair() -> None:
    """link_components' grid (dense slices) labels as the union-find over every pair within
    link_m does, on clouds dense to sparse and on chains just inside or outside the link."""
    from scipy.spatial import cKDTree

    from edge.components import GRID_FROM_POINTS, connected_labels, link_components

    rng = np.random.default_rng(8)
    xyz, _ = scene(1)
    clouds = [xyz[:, :2]]
    for n, spread in ((2500, 0.3), (3000, 3.0), (2200, 40.0)):
        clouds.append(rng.uniform(-spread, spread, (n, 2)) + rng.uniform(-300, 300, 2))
    t = np.arange(2400)[:, None] * np.array([[np.cos(0.3), np.sin(0.3)]])
    clouds += [t * 0.0799 + 7.0, t * 0.0801 - 3.0, t * 0.0799 * np.array([[1, -1]])]
    link = LidarStemConfig().link_m
    for xy in clouds:
        assert len(xy) >= GRID_FROM_POINTS
        want = connected_labels(len(xy), cKDTree(xy).query_pairs(link, output_type="ndarray"))
        got = link_components(xy, link)
        assert got[0] == want[0] and np.array_equal(got[1], want[1])
    assert link_components(clouds[-3], link)[0] == 1  # the chains: one piece, or all apart
    assert link_components(clouds[-2], link)[0] == len(clouds[-2])
    for xy in (clouds[0][:150], clouds[1][:400]):  # the grid below its default size too
        want = connected_labels(len(xy), cKDTree(xy).query_pairs(link, output_type="ndarray"))
        got = link_components(xy, link, grid_from_points=0)
        assert got[0] == want[0] and np.array_equal(got[1], want[1])


def ring(rng, centre, radius, z, n=24, noise=0.01):
    """One laser ring across the near side of a circular section at height z above the ground:
    n samples evenly spaced along the visible arc (as the azimuth steps fall), a random phase."""
    view = np.arctan2(SENSOR[1] - centre[1], SENSOR[0] - centre[0])
    half = np.arccos(min(radius / np.hypot(*(centre[:2] - SENSOR[:2])), 1.0))
    a = view - half + (np.arange(n) + rng.uniform()) * (2 * half / n)
    p = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)
    ray = p - SENSOR[:2]
    p += ray / np.linalg.norm(ray, axis=1)[:, None] * rng.normal(0, noise, (n, 1))
    return np.column_stack([p, np.full(n, ground(*centre[:2]) + z)])


@pytest.mark.parametrize("lean_deg", [0.0, 8.0, 14.0])
def test_finds_a_leaning_stem_with_its_lean(lean_deg: float) -> None:
    """A stem leaning away from the sensor, across the view or towards it, as the rings at each
    height see it (its centre moves along the lean with height): found in every case, its lean
    measured to a degree and its column followed up the leaning axis (a vertical column test
    rejects the upper and lower ends of a stem leaning 8 degrees or more along the line of
    sight; a stem within 3 degrees of vertical is taken as vertical)."""
    rng = np.random.default_rng(12)
    for azimuth in (0.0, np.pi / 2, np.pi):
        base = np.array([5.0, 1.0])
        lean = np.tan(np.radians(lean_deg)) * np.array([np.cos(azimuth), np.sin(azimuth)])
        pts = np.concatenate([ring(rng, base + lean * (z - 1.3), 0.15, z)
                              for z in np.arange(0.4, 2.4, 0.12)])
        g = rng.uniform(-8, 8, (8000, 2)) + np.array([5.0, 0.0])
        pts = np.concatenate([pts, np.column_stack([g, ground(*g.T)])])
        gz = ground(pts[:, 0], pts[:, 1])
        found = find_stems(pts, np.broadcast_to(SENSOR, pts.shape), gz, LidarStemConfig(),
                           Counter())
        assert len(found) == 1, (lean_deg, azimuth)
        stem = found[0]
        assert np.hypot(*(np.subtract(stem.lean, lean))) < np.tan(np.radians(1.0))
        assert np.ptp(pts[stem.index, 2] - gz[stem.index]) > 1.5  # the column, not the band


def test_a_stem_with_one_ring_in_the_band_is_left_to_its_column() -> None:
    """Undergrowth hides all but one ring of a stem's 1.0-1.6 m band (the rings above and below
    it are seen): found from its column. An arc of foliage at that height alone, with nothing
    above or below it, is not a column."""
    rng = np.random.default_rng(13)
    rings = [z for z in np.arange(0.4, 2.4, 0.12) if not 1.0 <= z <= 1.6] + [1.3]
    stem = np.concatenate([ring(rng, np.array([4.0, -1.0]), 0.2, z) for z in rings])
    leaf = ring(rng, np.array([3.0, 2.5]), 0.2, 1.3, noise=0.005)
    g = rng.uniform(-8, 8, (8000, 2)) + np.array([4.0, 0.0])
    pts = np.concatenate([stem, leaf, np.column_stack([g, ground(*g.T)])])
    rejections: Counter[str] = Counter()
    found = find_stems(pts, np.broadcast_to(SENSOR, pts.shape), ground(pts[:, 0], pts[:, 1]),
                       LidarStemConfig(), rejections)
    assert [(round(f.east_m), round(f.north_m)) for f in found] == [(4, -1)]
    assert rejections["not_a_column"] == 1


def foliage(rng, centre, radius, n):
    """n points spread through a ball of leaves of ``radius`` m centred at breast height."""
    p = rng.uniform(-1, 1, (4 * n, 3))
    p = p[np.linalg.norm(p, axis=1) <= 1][:n]
    xy = centre + radius * p[:, :2]
    return np.column_stack([xy, ground(*xy.T) + 1.1 + 0.8 * p[:, 2]])


def test_a_stem_in_undergrowth_is_split_out_of_the_foliage_touching_it() -> None:
    """A shrub touching a stem links its leaves to the bark at the 8 cm link, into a cluster too
    wide for a stem. Split at ``clutter_link_m`` the stem comes out of it, marked cluttered (its
    readings then book the clutter stage). Over 20 windows, each with the stem and alone: split,
    the stem is found in at least 17 (whole, in at most 3), and a part of the foliage passes
    for a stem in at most one window in five of each kind (19, 1 and 3, 1 here; in one window
    only: the fusion confirms a tree over several)."""
    found = {"whole": 0, "split": 0}
    false = {"stem": 0, "shrub": 0}
    for seed in range(20):
        rng = np.random.default_rng(seed)
        stem = visible_arc(rng, np.array([5.0, 0.0]), 0.15, np.arange(0.4, 2.4, 0.12),
                           noise=0.01)
        bush = foliage(rng, np.array([5.0, 0.62]), 0.5, 600)
        g = rng.uniform(-2, 2, (6000, 2)) + np.array([5.0, 0.0])
        soil = np.column_stack([g, ground(*g.T)])
        for kind, pts in (("stem", np.concatenate([stem, bush, soil])),
                          ("shrub", np.concatenate([bush, soil]))):
            sensors = np.broadcast_to(SENSOR, pts.shape)
            gz = ground(pts[:, 0], pts[:, 1])
            hits = {}
            for how, link in (("whole", 0.0), ("split", 0.04)):
                stems = find_stems(pts, sensors, gz, LidarStemConfig(clutter_link_m=link),
                                   Counter())
                hits[how] = [s for s in stems if np.hypot(s.east_m - 5.0, s.north_m) < 0.05]
                assert all(abs(s.radius_m - 0.15) < 0.04 for s in hits[how])
                if how == "split":
                    false[kind] += len(stems) > len(hits[how])
                if kind == "stem":
                    found[how] += bool(hits[how])
            # what only the split finds is marked cluttered; what the whole cluster gives is not
            assert not any(s.cluttered for s in hits["whole"])
            assert all(s.cluttered for s in hits["split"]) or hits["whole"]
    assert found["split"] >= 17 and found["whole"] <= 3
    assert false["stem"] <= 4 and false["shrub"] <= 4


def test_a_stem_noisier_than_the_finder_allows_is_tested_on_its_geometric_circle() -> None:
    """Range noise of 4.5 cm against the finder's 3 cm: on a noisy near-side arc the Kasa
    radius runs 1-2 cm small, which puts the stem's own noise inside its circle. The column
    check then tests the geometric circle of the column's points, and finds about half of the
    stems (0.53 of 120; 0.13 with the Kasa circle alone); nothing that is no stem is found."""
    hits = total = false = 0
    rejections: Counter[str] = Counter()
    for seed in range(10):
        rng = np.random.default_rng(seed)
        stems: list[tuple[np.ndarray, float]] = []
        while len(stems) < 12:
            c = rng.uniform([-10, -10], [10, 10])
            if np.hypot(*c) > 2 and all(np.hypot(*(c - s)) > 1.5 for s, _ in stems):
                stems.append((c, rng.uniform(0.08, 0.3)))
        pts = [visible_arc(rng, c, r, np.arange(0.4, 2.4, 0.06) + rng.uniform(0, 0.05),
                           noise=0.045, step_deg=0.2) for c, r in stems]
        g = rng.uniform(-12, 12, (20000, 2))
        pts.append(np.column_stack([g, ground(*g.T) + rng.normal(0, 0.02, len(g))]))
        xyz = np.concatenate(pts)
        found = find_stems(xyz, np.broadcast_to(SENSOR, xyz.shape), ground(xyz[:, 0], xyz[:, 1]),
                           LidarStemConfig(), rejections)
        centres = np.array([(f.east_m, f.north_m) for f in found]).reshape(-1, 2)
        truth = np.array([c for c, _ in stems])
        total += len(stems)
        hits += sum(bool(np.any(np.hypot(*(centres - c).T) < max(r, 0.1))) for c, r in stems)
        false += sum(np.min(np.hypot(*(truth - f).T)) > 0.4 for f in centres)
    assert hits / total > 0.4
    assert false == 0
    assert rejections["inner_circle_not_empty"] > 0  # the noise still costs some stems
