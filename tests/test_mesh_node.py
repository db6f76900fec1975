"""MeshNode over real Zenoh sessions (two nodes and a listener in this process, loopback): only
changed trees go out, removed trees become tombstones, non-finite trees are skipped and counted,
the status and the liveliness token are visible, the consensus is shared."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
import zenoh
from mesh_harness import free_ports, peer_config, until
from mesh_synth import forest, unit_view

from edge.errors import InputError
from edge.mesh.config import MeshConfig
from edge.mesh.node import MeshNode
from edge.outputs.inventory import format_inventory

ORIGIN = (61.8474, 24.2948, 180.0)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("node")
    p = free_ports(3)
    cfg = MeshConfig(publish_interval_s=0.05, full_refresh_s=3600.0, status_interval_s=0.2)
    a = MeshNode(peer_config(d / "a.json5", p[0], []), "s1", "a", ORIGIN, cfg)
    b = MeshNode(peer_config(d / "b.json5", p[1], [p[0]]), "s1", "b", ORIGIN, cfg)
    listener = zenoh.open(zenoh.Config.from_file(str(peer_config(d / "l.json5", p[2], p[:2]))))
    statuses: list[dict] = []
    sub = listener.declare_subscriber(
        "forest/s1/*/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
    yield a, b, statuses
    sub.undeclare()
    listener.close()
    a.close()
    b.close()


def test_only_changes_go_out_and_removals_are_tombstones(pair):
    a, b, _ = pair
    rng = np.random.default_rng(1)
    truth = forest(rng, 20)
    trees, sp, sd, _ = unit_view(rng, truth, np.ones(20, bool), 0.03, 0.05, unit="a")
    assert a.publish(trees, sp, sd) == 20
    assert until(lambda: b.stats()["units_held"].get("a") == 20)
    sent = a.stats()["records_sent"]
    assert a.publish(trees, sp, sd) == 0  # nothing changed: nothing queued
    changed = [replace(t, n_obs=t.n_obs + 1) if t.tree_id <= 3 else t for t in trees]
    assert a.publish(changed, sp, sd) == 3
    assert until(lambda: a.stats()["records_sent"] == sent + 3)
    assert a.publish(changed[1:], sp[1:], sd[1:]) == 1  # tree 1 is gone: one tombstone
    assert until(lambda: b.stats()["consensus_trees"] == 19)
    bad = replace(trees[0], tree_id=99, east_m=float("nan"))
    a.publish([*changed[1:], bad], [*sp[1:], 0.5], [*sd[1:], 0.5])
    assert a.stats()["skipped_own_trees"] == 1


def test_consensus_status_and_liveliness(pair):
    a, b, statuses = pair
    rng = np.random.default_rng(2)
    truth = forest(rng, 20)
    trees, sp, sd, _ = unit_view(rng, truth, truth[:, 1] > 0, 0.03, 0.05, unit="b")
    b.publish(trees, sp, sd)
    b.publish_status({"state": "testing"})
    assert until(lambda: format_inventory(a.consensus_rows())
                  == format_inventory(b.consensus_rows())
                  and a.stats()["units_held"].get("b") == len(trees))
    assert {"a", "b"} <= {u for r in a.consensus_rows() for u in r.units}
    assert until(lambda: any(s.get("state") == "testing" and s["unit"] == "b"
                              for s in list(statuses)))
    assert a.stats()["peers_alive"] == ["b"]


def test_bad_config_and_ids_are_input_errors(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', no_such_key: 1 }")
    with pytest.raises(InputError):
        MeshNode(bad, "s", "u", ORIGIN)
    with pytest.raises(InputError):
        MeshNode(bad, "s/x", "u", ORIGIN)


@pytest.mark.parametrize("uptime_s", [None, 5.0])  # 5.0: the box was booted 5 s ago
def test_flush_respects_the_rate_limit_unless_full(tmp_path, monkeypatch, uptime_s):
    if uptime_s is not None:  # the monotonic clock counts from the boot (Linux)
        real, boot = time.monotonic, time.monotonic() - uptime_s
        monkeypatch.setattr(time, "monotonic", lambda: real() - boot)
    rng = np.random.default_rng(3)
    trees, sp, sd, _ = unit_view(rng, forest(rng, 5), np.ones(5, bool), 0.03, 0.05, unit="r")
    cfg = MeshConfig(publish_interval_s=3600.0, full_refresh_s=3600.0)
    with MeshNode(peer_config(tmp_path / "r.json5", free_ports(1)[0], []), "s2", "r", ORIGIN,
                  cfg) as node:
        for k in range(5):
            node.publish([replace(t, n_obs=t.n_obs + k) for t in trees], sp, sd)
            node.flush(full=False)
        st = node.stats()  # the first delta went out at once, the next four were held back
        assert st["messages_sent"] == 1 and st["records_sent"] == 5
        node.flush(full=True)
        st = node.stats()
        assert st["messages_sent"] == 2 and st["records_sent"] == 10
