"""Three mesh units in separate processes (real Zenoh sessions on loopback) under faults: the
consensus every unit writes must end up byte-identical and name every unit, after a kill -9 and
restart, a late joiner, a 10 s partition and its heal, and a garbage-sending peer (which must
neither crash a unit nor move the consensus).

The units are tests/mesh_unit.py processes playing synthetic unit views through a real
MeshNode; the full replay path (edge replay --zenoh) is tests/test_mesh_fleet.py.
"""

from __future__ import annotations

import time

from mesh_harness import (
    HERE,
    Relay,
    Unit,
    free_ports,
    peer_config,
    units_column,
    wait_identical,
)

GARBAGE = HERE / "mesh_garbage.py"

ALL = {"u0", "u1", "u2"}
CONVERGE_S = 20.0


def _mesh(tmp_path, name, relay_u2=False):
    """Configs for u0 <- u1 <- u2 (u2 through relays when asked)."""
    p = free_ports(5)
    d = tmp_path / name
    d.mkdir()
    cfgs = [peer_config(d / "u0.json5", p[0], []), peer_config(d / "u1.json5", p[1], [p[0]])]
    relays: list[Relay] = []
    if relay_u2:
        relays = [Relay(p[3], p[0]), Relay(p[4], p[1])]
        cfgs.append(peer_config(d / "u2.json5", p[2], [p[3], p[4]]))
    else:
        cfgs.append(peer_config(d / "u2.json5", p[2], [p[0], p[1]]))
    return d, cfgs, relays, p


def _agreeing(units, timeout_s):
    """The consensus text once the given units agree (None if they do not within timeout)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        texts = [u.consensus() for u in units]
        if texts[0] is not None and all(t == texts[0] for t in texts):
            return texts[0]
        time.sleep(0.1)
    return None


def _stop_all(units):
    for u in units:
        u.stop()
    return [u.consensus() for u in units]


def test_fault_free_then_garbage_peer_changes_nothing(tmp_path):
    d, cfgs, _, ports = _mesh(tmp_path, "clean")
    units = [Unit(d / f"out{k}", cfgs[k], f"u{k}", f"7:{k}") for k in range(3)]
    try:
        text, _waited = wait_identical(units, ALL, CONVERGE_S, min_rows=20)
        evil_cfg = peer_config(d / "evil.json5", free_ports(1)[0], ports[:3])
        evil = Unit(d / "evil", evil_cfg, "evil", "7:0", "--seconds", "4", script=GARBAGE)
        assert evil.proc is not None and evil.proc.wait(timeout=60) == 0
        time.sleep(1.0)
        after = [u.consensus() for u in units]
        assert all(a == text for a in after), "the garbage peer moved the consensus"
    finally:
        finals = _stop_all(units)
    assert all(f == text for f in finals)
    for u in units:
        st = u.stats()
        assert st["rejected"], "the garbage was not seen and counted"
        assert {"flood", "sigma_too_small", "absurd_coordinate", "unknown_version",
                "truncated"} <= set(st["rejected"])
        assert "evil" not in st["units_held"]
        assert st["records_sent"] > 0 and st["bytes_sent"] > 0


def test_kill9_and_restart_then_late_joiner(tmp_path):
    d, cfgs, _, _ = _mesh(tmp_path, "kill")
    units = [Unit(d / f"out{k}", cfgs[k], f"u{k}", f"7:{k}", "--steps", "20") for k in (0, 1)]
    try:
        time.sleep(2.0)  # u1 is half way through its trees
        units[1].kill9()
        units[1].start()  # same unit id, new epoch: its old state is replaced
        wait_identical(units, {"u0", "u1"}, CONVERGE_S, min_rows=10)
        late = Unit(d / "out2", cfgs[2], "u2", "7:2", "--steps", "1")
        units.append(late)
        text, _waited = wait_identical(units, ALL, CONVERGE_S, min_rows=20)
    finally:
        finals = _stop_all(units)
    assert all(f == text for f in finals)
    assert units[1].stats()["epoch_ns"] > 0


def test_partition_and_heal(tmp_path):
    d, cfgs, relays, _ = _mesh(tmp_path, "part", relay_u2=True)
    units = [Unit(d / f"out{k}", cfgs[k], f"u{k}", f"7:{k}", "--steps", "30",
                  "--full-refresh", "120") for k in range(3)]
    try:
        time.sleep(1.5)
        for r in relays:
            r.cut()
        time.sleep(10.0)  # u0 and u1 go on publishing while u2 is cut off
        mid = _agreeing(units[:2], 5.0)
        assert mid is not None, "u0 and u1 did not agree during the partition"
        assert units[2].consensus() != mid, "the partition did not cut u2 off"
        for r in relays:
            r.heal()
        text, _ = wait_identical(units, ALL, CONVERGE_S, min_rows=20)
    finally:
        finals = _stop_all(units)
        for r in relays:
            r.close()
    assert all(f == text for f in finals)
    # without full refreshes, u2 caught up through the state query after the heal
    assert units[2].stats()["state_replies_received"] > 0
    assert units_column(text) == ALL


def test_units_column_helper():
    assert units_column("h\n1,a;b\n2,c\n") == {"a", "b", "c"}


def test_star_through_a_base_station_router(tmp_path):
    """deploy/zenoh/router.json5 (a router session here) and three units with client.json5."""
    import json

    import zenoh

    deploy = HERE.parent / "deploy" / "zenoh"
    port = free_ports(1)[0]
    rcfg = zenoh.Config.from_file(str(deploy / "router.json5"))
    rcfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(rcfg)
    connect = f"connect/endpoints={json.dumps([f'tcp/127.0.0.1:{port}'])}"
    units = [Unit(tmp_path / f"out{k}", deploy / "client.json5", f"u{k}", f"7:{k}",
                  "--set", connect) for k in range(3)]
    try:
        text, _ = wait_identical(units, ALL, CONVERGE_S, min_rows=20)
    finally:
        finals = _stop_all(units)
        router.close()
    assert all(f == text for f in finals)
