"""The consensus as a pure function: deterministic whatever the arrival order, honest against a
synthetic truth, more certain where units overlap, offsets recovered, no unit counted twice."""

from __future__ import annotations

import random

import numpy as np
import pytest
from mesh_synth import T0, forest, unit_view

from edge.mesh import wire
from edge.mesh.config import MeshConfig
from edge.mesh.consensus import reconcile
from edge.mesh.state import MeshState
from edge.outputs.inventory import format_inventory, rows_from_trees

ORIGIN = (61.8474, 24.2948, 180.0)
CRC = wire.origin_crc(ORIGIN)
BANDS = ((-20.0, 5.0, 0.01), (-8.0, 15.0, 0.15), (4.0, 21.0, 0.15))


def _messages(rng, truth, bands=BANDS, sigma_random=0.03):
    """(unit, payload) of each unit's view, plus the true offsets."""
    out, offsets = [], {}
    for k, (lo, hi, so) in enumerate(bands):
        seen = (truth[:, 1] > lo) & (truth[:, 1] < hi)
        trees, sp, sd, off = unit_view(rng, truth, seen, sigma_random, so, unit=f"u{k}")
        offsets[f"u{k}"] = off
        for start in range(0, len(trees), 7):  # several batches per unit
            chunk = slice(start, start + 7)
            rec = wire.encode_trees(trees[chunk], [1] * len(trees[chunk]), T0, sp[chunk],
                                    sd[chunk])
            out.append((f"u{k}", wire.encode(0, 100 + k, T0, start, CRC, rec)))
    return out, offsets


def _consensus(messages, config=None):
    state = MeshState(config or MeshConfig(), CRC)
    for unit, payload in messages:
        state.ingest_payload(unit, payload, 0.0, rate_limit=False)
    return reconcile(state.snapshot(), config or MeshConfig())


def test_independent_of_arrival_order():
    rng = np.random.default_rng(3)
    messages, _ = _messages(rng, forest(rng, 50))
    texts = set()
    for seed in range(5):
        shuffled = messages[:]
        random.Random(seed).shuffle(shuffled)
        cons = _consensus(shuffled + shuffled[:4])  # duplicates change nothing
        texts.add(format_inventory(rows_from_trees(cons.trees, ORIGIN)))
    assert len(texts) == 1


def test_honest_and_more_certain_where_units_overlap():
    inside, ratios, n_multi = [], [], 0
    for rep in range(25):
        rng = np.random.default_rng(100 + rep)
        truth = forest(rng, 50)
        messages, _ = _messages(rng, truth)
        cons = _consensus(messages)
        seen_total = sum(((truth[:, 1] > lo) & (truth[:, 1] < hi)).sum() for lo, hi, _ in BANDS)
        assert len(cons.trees) < seen_total  # shared trees merged
        for t in cons.trees:
            i = int(np.argmin(np.hypot(truth[:, 0] - t.east_m, truth[:, 1] - t.north_m)))
            res = np.array([t.east_m, t.north_m]) - truth[i, :2]
            inside.append(res @ np.linalg.solve(t.cov_en, res) <= 5.991)
            if len(t.units) > 1:
                n_multi += 1
                best = min(0.03**2 + BANDS[int(u[1])][2] ** 2 for u in t.units)
                ratios.append(np.sqrt(np.trace(t.cov_en) / 2 / best))
    assert n_multi > 100
    assert 0.93 <= np.mean(inside) <= 0.995
    assert max(ratios) < 1.0


def test_offsets_are_recovered_and_applied():
    rng = np.random.default_rng(11)
    truth = forest(rng, 60)
    messages, offsets = _messages(rng, truth)
    cons = _consensus(messages, MeshConfig(offset_share=0.9))
    for o in cons.offsets:
        assert o.estimated and o.shared >= 3
        true = offsets[o.unit]
        assert abs(o.east_m - true[0]) < 4 * o.sigma_east_m + 0.01
        assert abs(o.north_m - true[1]) < 4 * o.sigma_north_m + 0.01
    float_unit = next(o for o in cons.offsets if o.unit == "u1")
    assert float_unit.sigma_east_m < 0.15  # better known than its prior


def test_one_unit_never_counted_twice_and_far_trees_stay_apart():
    rng = np.random.default_rng(2)
    truth = np.array([[0.0, 0.0, 30.0], [0.25, 0.0, 30.0], [5.0, 5.0, 20.0]])
    a, sa, da, _ = unit_view(rng, truth, np.array([True, True, False]), 0.03, 0.0, unit="a")
    b, sb, db, _ = unit_view(rng, truth, np.array([True, False, True]), 0.03, 0.0, unit="b")
    msgs = [("a", wire.encode(0, 1, T0, 1, CRC, wire.encode_trees(a, [1, 1], T0, sa, da))),
            ("b", wire.encode(0, 1, T0, 1, CRC, wire.encode_trees(b, [1, 1], T0, sb, db)))]
    cons = _consensus(msgs)
    assert sorted(t.units for t in cons.trees) == [("a",), ("a", "b"), ("b",)]
    assert all(t.n_obs in (10, 20) for t in cons.trees)


def test_empty_and_single_unit():
    assert _consensus([]).trees == []
    rng = np.random.default_rng(4)
    truth = forest(rng, 10)
    t, sp, sd, _ = unit_view(rng, truth, np.ones(10, bool), 0.03, 0.05, unit="solo")
    cons = _consensus([("solo", wire.encode(0, 1, T0, 1, CRC,
                                            wire.encode_trees(t, [1] * 10, T0, sp, sd)))])
    assert len(cons.trees) == 10 and not cons.offsets[0].estimated
    for tree, mine in zip(cons.trees, t, strict=True):
        assert tree.east_m == pytest.approx(mine.east_m, abs=5e-4)
        assert np.allclose(tree.cov_en, mine.cov_en, rtol=2e-3)
