"""The tree map: association, lifecycle, duplicate merging, determinism."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.errors import ConfigError
from edge.fusion import FusionConfig, TrackStatus, TreeMap
from edge.fusion.synthetic import T0_NS, forest, observation, scans
from edge.outputs.inventory import format_inventory, rows_from_trees

ORIGIN = (60.0, 24.0, 10.0)
SCAN_NS = 100_000_000


def _obs(k: int, e: float, n: float, dbh: float = 30.0, **kw):
    return observation(T0_NS + k * SCAN_NS, e, n, dbh, **kw)


def _quiet(k: int, e: float, n: float, dbh: float = 30.0):
    """An observation with small sigmas (1 cm position, 0.5 cm DBH)."""
    return _obs(
        k,
        e,
        n,
        dbh,
        sigma_pos_random_m=0.01,
        sigma_pos_systematic_m=0.005,
        sigma_dbh_random_cm=0.5,
        sigma_dbh_systematic_cm=0.3,
    )


def test_lifecycle_tentative_then_confirmed_after_three_observations():
    treemap = TreeMap(FusionConfig(confirm_hits=3))
    assert treemap.update([_quiet(0, 1.0, 2.0)]) == []
    assert treemap.trees() == []
    assert [t.status for t in treemap.tracks()] == [TrackStatus.TENTATIVE]
    assert treemap.update([_quiet(1, 1.005, 2.0)]) == []
    changed = treemap.update([_quiet(2, 0.995, 2.0)])
    assert len(changed) == 1
    (tree,) = treemap.trees()
    assert tree.tree_id == changed[0]
    assert tree.n_obs == 3
    assert abs(tree.east_m - 1.0) < 0.02 and abs(tree.north_m - 2.0) < 0.02


def test_tentative_track_dropped_after_window_confirmed_one_kept():
    config = FusionConfig(confirm_hits=3, tentative_window_s=2.0)
    treemap = TreeMap(config)
    for k in range(3):
        treemap.update([_quiet(k, 0.0, 0.0)])
    treemap.update([_quiet(3, 10.0, 0.0)])  # a one-off (a bush): tentative
    assert len(treemap.tracks()) == 2
    treemap.update([_quiet(3 + 19, 0.0, 0.0)])  # 1.9 s later: still inside the window
    assert len(treemap.tracks()) == 2
    treemap.update([_quiet(3 + 21, 0.0, 0.0)])  # 2.1 s after the one-off: dropped
    tracks = treemap.tracks()
    assert len(tracks) == 1 and tracks[0].status is TrackStatus.CONFIRMED
    treemap.update([_quiet(1000, 50.0, 50.0)])  # 100 s on: a confirmed tree stays
    assert [t.n_obs for t in treemap.trees()] == [5]


def test_nearby_trees_stay_separate_with_their_own_observations():
    rng = np.random.default_rng(3)
    truth = [(0.0, 0.0, 20.0), (0.35, 0.0, 24.0), (0.1, 0.4, 18.0)]  # stems 35-40 cm apart
    treemap = TreeMap(FusionConfig())
    for k in range(40):
        batch = [
            _obs(
                k,
                e + rng.normal(0, 0.02),
                n + rng.normal(0, 0.02),
                d + rng.normal(0, 1.0),
                sigma_pos_systematic_m=0.005,
            )
            for e, n, d in truth
        ]
        treemap.update(batch)
    trees = treemap.trees()
    assert len(trees) == 3
    assert sorted(t.n_obs for t in trees) == [40, 40, 40]
    for e, n, d in truth:
        best = min(trees, key=lambda t: np.hypot(t.east_m - e, t.north_m - n))
        assert np.hypot(best.east_m - e, best.north_m - n) < 0.03
        assert abs(best.dbh_cm - d) < 1.5


def test_global_assignment_beats_greedy_nearest_neighbour():
    """Observation 1 (of A) lies nearer to B than to A; greedy would steal B from observation 2."""
    treemap = TreeMap(FusionConfig(search_radius_m=1.0))
    for k in range(5):
        treemap.update(
            [
                _obs(k, 0.0, 0.0, 12.0, sigma_pos_random_m=0.05),
                _obs(k, 0.2, 0.0, 12.0, sigma_pos_random_m=0.05),
            ]
        )
    a, b = treemap.trees()
    assert a.east_m < b.east_m
    changed = treemap.update(
        [
            _obs(9, 0.12, 0.0, 12.0, sigma_pos_random_m=0.05),
            _obs(9, 0.30, 0.0, 12.0, sigma_pos_random_m=0.05),
        ]
    )
    assert changed == [a.tree_id, b.tree_id]
    assert len(treemap.tracks()) == 2  # no new track
    a2, b2 = treemap.trees()
    assert a2.east_m > a.east_m and b2.east_m > b.east_m  # each moved towards its own observation
    assert (a2.n_obs, b2.n_obs) == (6, 6)


def test_one_scan_seeing_a_stem_twice_gives_one_tree():
    """Camera and LiDAR candidates of the same stem in each scan: duplicates are merged."""
    rng = np.random.default_rng(5)
    treemap = TreeMap(FusionConfig())
    for k in range(10):
        batch = [
            _obs(k, 2.0 + rng.normal(0, 0.02), 3.0 + rng.normal(0, 0.02), 25 + rng.normal(0, 1))
            for _ in range(2)
        ]
        treemap.update(batch)
    (tree,) = treemap.trees()
    assert tree.n_obs == 20


def test_merging_is_what_removes_the_duplicates():
    """The same scans with merging disabled keep two trees for the one stem."""
    rng = np.random.default_rng(5)
    kept = TreeMap(FusionConfig(merge_max_distance_m=0.0))
    for k in range(10):
        batch = [
            _obs(k, 2.0 + rng.normal(0, 0.02), 3.0 + rng.normal(0, 0.02), 25 + rng.normal(0, 1))
            for _ in range(2)
        ]
        kept.update(batch)
    confirmed = [t for t in kept.tracks() if t.status is TrackStatus.CONFIRMED]
    assert len(confirmed) == 2
    # the output still reports one: a centre inside another stem is not a second tree
    assert len(kept.shadowed()) == 1 and len(kept.trees()) == 1


def test_a_bad_reading_inside_a_stem_is_not_reported_and_the_evidence_decides():
    """Half-DBH readings at a big stem's centre (a partial arc, a branch) fail the DBH gate and
    form their own track; two stems cannot stand inside one another, so only the track with
    more observations is reported, and its estimate is untouched."""
    rng = np.random.default_rng(8)
    treemap = TreeMap(FusionConfig(confirm_hits=3))
    for k in range(40):
        batch = [_obs(k, 1.0 + rng.normal(0, 0.01), 2.0 + rng.normal(0, 0.01), 48 + rng.normal())]
        if 10 <= k < 16:  # six bad readings, 5 cm off the centre, half the diameter
            batch.append(_obs(k, 1.05, 2.0, 23.0 + rng.normal(0, 0.5)))
        treemap.update(batch)
    confirmed = [t for t in treemap.tracks() if t.status is TrackStatus.CONFIRMED]
    assert len(confirmed) == 2
    (tree,) = treemap.trees()
    assert tree.n_obs == 40 and abs(tree.dbh_cm - 48.0) < 1.0
    assert treemap.shadowed() == [max(t.track_id for t in confirmed)]
    assert len(treemap) == 1
    # a small stem beside the big one (circles touching, not inside) stays a tree
    for k in range(40, 50):
        treemap.update([_obs(k, 1.0 + 0.24 + 0.06, 2.0, 12.0 + rng.normal(0, 0.5))])
    assert len(treemap.trees()) == 2


def test_two_confirmed_duplicates_merge_into_the_lower_id():
    """Two candidates of one stem in each scan: two tentative tracks (never merged while both are
    tentative), confirmed together, then merged into the lower id."""
    treemap = TreeMap(FusionConfig(confirm_hits=3))
    for k in range(2):
        treemap.update([_quiet(k, 0.0, 0.0), _quiet(k, 0.01, 0.0)])
    assert [(t.track_id, t.status) for t in treemap.tracks()] == [
        (1, TrackStatus.TENTATIVE),
        (2, TrackStatus.TENTATIVE),
    ]
    changed = treemap.update([_quiet(2, 0.0, 0.0), _quiet(2, 0.01, 0.0)])
    assert changed == [1] and treemap.last_removed == [2]
    (tree,) = treemap.trees()
    assert tree.n_obs == 6
    assert abs(tree.east_m - 0.005) < 0.002


def test_distinct_stems_with_different_dbh_are_not_merged():
    treemap = TreeMap(FusionConfig())
    for k in range(10):
        treemap.update([_quiet(k, 0.0, 0.0, 20.0), _quiet(k, 0.25, 0.0, 30.0)])
    assert len(treemap.trees()) == 2


def _csv(treemap: TreeMap) -> str:
    return format_inventory(rows_from_trees(treemap.trees(), ORIGIN))


def test_same_observations_give_identical_csv_bytes():
    rng = np.random.default_rng(11)
    batches = scans(forest(60, rng), 12, rng)
    a, b = TreeMap(), TreeMap()
    for batch in batches:
        a.update(batch)
        b.update(list(batch))
    assert len(a.trees()) == 60
    assert _csv(a).encode() == _csv(b).encode()


@settings(max_examples=10, deadline=None)
@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_order_inside_a_batch_does_not_change_the_map(seed):
    rng = np.random.default_rng(seed)
    trees = forest(12, rng, spacing_m=0.8)  # dense: neighbours inside the search radius
    batches = scans(trees, 6, rng)
    shuffler = random.Random(seed)
    a, b = TreeMap(), TreeMap()
    for batch in batches:
        a.update(batch)
        shuffled = list(batch)
        shuffler.shuffle(shuffled)
        b.update(shuffled)
    assert _csv(a) == _csv(b)
    assert len(a.trees()) == len(trees)


def test_unusable_observations_are_skipped_counted_and_the_rest_fused():
    good = _quiet(0, 1.0, 1.0)
    bad = [
        dataclasses.replace(good, east_m=float("nan")),
        dataclasses.replace(good, dbh_cm=-3.0),
        dataclasses.replace(good, cov_en_random=np.zeros((2, 2))),
        dataclasses.replace(good, cov_en_systematic=np.array([[1.0, 0.0], [0.0, -1.0]])),
    ]
    treemap = TreeMap(FusionConfig(confirm_hits=1))
    changed = treemap.update([*bad, good])
    assert len(changed) == 1 and treemap.trees()[0].n_obs == 1
    assert treemap.skipped == {
        "non_finite": 1,
        "non_positive_dbh_or_sigma": 1,
        "bad_covariance": 2,
    }


def test_config_values_out_of_range_are_config_errors():
    with pytest.raises(ConfigError, match=r"fusion\.gate_probability"):
        FusionConfig(gate_probability=1.0)
    with pytest.raises(ConfigError, match=r"fusion\.confirm_hits"):
        FusionConfig(confirm_hits=0)
