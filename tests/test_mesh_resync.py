"""A unit that lost some of a peer's messages asks for its state again once the peer's status
says it sent more (edge.mesh.resync): the rule on its own, the digest the state keeps, and two
real MeshNodes on loopback, one of which drops most of the other's deltas to its flood limit."""

from __future__ import annotations

import time

import numpy as np
from mesh_harness import free_ports, peer_config, until
from mesh_synth import forest, unit_view

from edge.mesh.config import MeshConfig
from edge.mesh.node import MeshNode
from edge.mesh.resync import RETRY_INTERVALS, Resync, announced_digest
from edge.mesh.state import Digest, MeshState
from edge.mesh.wire import KIND_DELTA, encode, encode_trees, origin_crc

ORIGIN = (61.8474, 24.2948, 180.0)


def test_behind_means_less_of_the_same_epoch_or_an_older_one():
    d = Digest(10, 5, 9)
    assert d.behind(None) and d.behind(Digest(9, 5, 9))
    assert d.behind(Digest(10, 4, 9)) and d.behind(Digest(10, 5, 8))
    assert not d.behind(Digest(10, 5, 9))
    assert not d.behind(Digest(10, 6, 12))  # got more since the status was sent
    assert not d.behind(Digest(11, 1, 1))  # a newer epoch than this (old) status
    assert not Digest(10, 0, 0).behind(None)  # nothing sent yet


def test_the_state_keeps_the_digest_of_what_it_holds():
    rng = np.random.default_rng(4)
    trees, sp, sd, _ = unit_view(rng, forest(rng, 6), np.ones(6, bool), 0.03, 0.05, unit="p")
    crc = origin_crc(ORIGIN)
    state = MeshState(MeshConfig(), crc)
    assert state.digest("p") is None
    recs = encode_trees(trees, [0] * 6, 0, sp, sd)
    recs["version"] = [1, 1, 1, 1, 2, 3]
    state.ingest_payload("p", encode(KIND_DELTA, 7, 0, 1, crc, recs[:4]), 0.0)
    assert state.digest("p") == Digest(7, 4, 4)
    state.ingest_payload("p", encode(KIND_DELTA, 7, 0, 2, crc, recs), 0.0)
    assert state.digest("p") == Digest(7, 6, 9)
    state.ingest_payload("p", encode(KIND_DELTA, 7, 0, 3, crc, recs[:2]), 0.0)  # replayed
    assert state.digest("p") == Digest(7, 6, 9)
    recs["version"] += 1
    state.ingest_payload("p", encode(KIND_DELTA, 7, 0, 4, crc, recs[:1]), 0.0)
    assert state.digest("p") == Digest(7, 6, 10)
    state.ingest_payload("p", encode(KIND_DELTA, 8, 0, 1, crc, recs[:2]), 0.0)  # restarted
    assert state.digest("p") == Digest(8, 2, 4)


def test_asks_once_the_same_digest_comes_twice_and_not_too_often():
    rule = Resync(min_interval_s=1.0)
    held = Digest(1, 3, 3)
    a1, a2 = Digest(1, 5, 5), Digest(1, 6, 6)
    assert not rule.wants_query("p", a1, held, 0.0)  # the first: deltas may be on their way
    assert rule.wants_query("p", a1, held, 0.2)
    assert not rule.wants_query("p", a1, held, 1.4)  # asked for this one already
    assert rule.wants_query("p", a1, held, 0.2 + RETRY_INTERVALS)  # ... long enough ago
    assert not rule.wants_query("q", a2, held, 4.3)
    assert not rule.wants_query("q", a2, held, 4.6)  # another unit, but within the interval
    assert rule.wants_query("q", a2, held, 5.3)
    assert not rule.wants_query("p", a1, a1, 10.0)  # not behind
    assert not rule.wants_query("p", a2, held, 20.0) and not rule.wants_query("p", a1, held, 21)


def test_announced_digest_takes_three_non_negative_integers_only():
    assert announced_digest({"digest": [1, 2, 3]}) == Digest(1, 2, 3)
    for bad in ({}, {"digest": [1, 2]}, {"digest": [1, 2, -3]}, {"digest": [1, 2, 3.0]},
                {"digest": "1,2,3"}, {"digest": [1, 2, True]}, {"digest": [2**64, 0, 0]}):
        assert announced_digest(bad) is None


def test_a_unit_that_dropped_deltas_catches_up_from_the_status(tmp_path):
    rng = np.random.default_rng(5)
    trees, sp, sd, _ = unit_view(rng, forest(rng, 60), np.ones(60, bool), 0.03, 0.05, unit="a")
    p = free_ports(2)
    # no full refresh to repair anything: only a state query can
    fast = dict(publish_interval_s=0.05, full_refresh_s=3600.0, status_interval_s=0.2)
    a = MeshNode(peer_config(tmp_path / "a.json5", p[0], []), "s3", "a", ORIGIN,
                 MeshConfig(**fast))
    b = MeshNode(peer_config(tmp_path / "b.json5", p[1], [p[0]]), "s3", "b", ORIGIN,
                 MeshConfig(**fast, max_messages_per_s=1.0, burst_messages=2))
    try:
        assert until(lambda: "a" in b.stats()["peers_alive"]
                      and "b" in a.stats()["peers_alive"], 10.0)
        time.sleep(2.5)  # b's flood bucket refills after its first query's replies
        for k in range(1, 21):  # 20 deltas of 3 new trees each, faster than b takes them
            a.publish(trees[:3 * k], sp[:3 * k], sd[:3 * k])
            time.sleep(0.07)
        assert b.stats()["rejected"].get("flood", 0) > 0, "b dropped nothing: no test"
        assert until(lambda: b.stats()["units_held"].get("a") == 60, 15.0), b.stats()
        assert b.stats()["resync_queries"] >= 1
        assert b.stats()["digest"] == [b.epoch_ns, 0, 0]
        assert a.stats()["digest"] == [a.epoch_ns, 60, 60]
    finally:
        a.close()
        b.close()
