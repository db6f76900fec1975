"""The mesh wire codec and the state it feeds: sizes, round trips, every rejection reason,
idempotence and order independence."""

from __future__ import annotations

import itertools
import struct

import numpy as np
import pytest
from mesh_synth import T0, forest, unit_view

from edge.mesh import wire
from edge.mesh.config import MeshConfig
from edge.mesh.state import MeshState

ORIGIN = (61.8474, 24.2948, 180.0)
CRC = wire.origin_crc(ORIGIN)


@pytest.fixture(scope="module")
def trees():
    rng = np.random.default_rng(5)
    truth = forest(rng, 30)
    t, sp, sd, _ = unit_view(rng, truth, np.ones(30, bool), 0.03, 0.1, unit="a")
    return t, sp, sd


def _message(trees, versions=None, kind=wire.KIND_DELTA, epoch=10, seq=1, crc=CRC):
    t, sp, sd = trees
    rec = wire.encode_trees(t, versions or [1] * len(t), T0, sp, sd)
    return wire.encode(kind, epoch, T0, seq, crc, rec)


def test_sizes_fit_the_budget(trees):
    payload = _message(trees)
    assert wire.RECORD.itemsize <= 40
    assert len(payload) == wire.HEADER.size + 39 * len(trees[0])


def test_round_trip_within_quantization(trees):
    t = trees[0]
    batch = wire.decode(_message(trees))
    v = wire.to_values(batch.records, batch.base_ns)
    assert len(batch.records) == len(t) and not batch.rejected
    for i, tree in enumerate(t):
        assert abs(v.east_m[i] - tree.east_m) <= 0.0005
        assert abs(v.north_m[i] - tree.north_m) <= 0.0005
        assert abs(v.dbh_cm[i] - tree.dbh_cm) <= 0.005
        assert np.allclose(v.cov_en[i], tree.cov_en, rtol=2e-3)
        assert abs(np.sqrt(v.var_dbh[i]) - tree.sigma_dbh_cm) <= 0.0005
        assert abs(v.sys_pos[i] - trees[1][i]) <= 0.5 / 255 + 1e-12
        assert v.n_obs[i] == tree.n_obs
        assert abs(v.first_ns[i] - tree.first_seen_ns) < 1_000_000
        assert wire.based_on_of(int(v.flags[i])) == "circle+lidar"


def test_encoder_refuses_non_finite(trees):
    t = trees[0][0]
    bad = type(t)(**{**t.__dict__, "east_m": float("nan")})
    with pytest.raises(ValueError):
        wire.encode_trees([bad], [1], T0)


def _corrupt(trees, field, value):
    payload = bytearray(_message(trees))
    rec = np.frombuffer(payload, dtype=wire.RECORD, offset=wire.HEADER.size).copy()
    rec[field][0] = value
    return bytes(payload[: wire.HEADER.size]) + rec.tobytes()


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("sigma_e", 0, "sigma_too_small"),
        ("sigma_n", 3, "sigma_too_small"),
        ("sigma_dbh", 0, "sigma_too_small"),
        ("east_mm", 2**31 - 1, "absurd_coordinate"),
        ("north_mm", -(2**31), "absurd_coordinate"),
        ("dbh", 0, "absurd_dbh"),
        ("dbh", 65535, "absurd_dbh"),
        ("rho", 32767, "bad_correlation"),
        ("sys_pos", 255, "bad_share"),
        ("n_obs", 0, "no_observations"),
        ("version", 0, "bad_version"),
        ("last_ms", -5000, "bad_times"),
        ("flags", 0x40, "bad_flags"),
    ],
)
def test_out_of_range_records_are_dropped_and_counted(trees, field, value, reason):
    batch = wire.decode(_corrupt(trees, field, value))
    assert batch.rejected == {reason: 1}
    assert len(batch.records) == len(trees[0]) - 1  # the rest of the batch is kept


def test_malformed_messages_raise_typed_errors(trees):
    good = _message(trees)
    cases = {
        "truncated": good[:-7],
        "trailing_bytes": good + b"\0",
        "bad_magic": b"XX" + good[2:],
        "unknown_version": good[:2] + bytes([9]) + good[3:],
        "unknown_kind": good[:3] + bytes([7]) + good[4:],
        "bad_epoch": struct.pack("<2sBBqqIHI", b"EM", 1, 0, 0, T0, 1, 0, CRC),
        "oversized": struct.pack("<2sBBqqIHI", b"EM", 1, 0, 5, T0, 1, 60000, CRC),
    }
    cases["truncated_header"] = good[:10]
    for reason, payload in cases.items():
        with pytest.raises(wire.WireError) as info:
            wire.decode(payload)
        assert info.value.reason == reason.replace("_header", ""), reason
    nan_blob = np.full(40, np.nan).tobytes()
    with pytest.raises(wire.WireError):
        wire.decode(nan_blob)


def test_state_is_idempotent_and_order_independent(trees):
    t, sp, sd = trees
    first = _message(trees, [1] * len(t), seq=1)
    moved = [type(x)(**{**x.__dict__, "east_m": x.east_m + 0.05}) for x in t]
    second = _message((moved, sp, sd), [2] * len(t), seq=2)
    snaps = []
    for order in itertools.permutations([first, second, first]):
        state = MeshState(MeshConfig(), CRC)
        for payload in order:
            state.ingest_payload("a", payload, 0.0)
        snaps.append(state.snapshot().records.tobytes())
    assert len(set(snaps)) == 1
    state = MeshState(MeshConfig(), CRC)
    state.ingest_payload("a", second, 0.0)
    assert not state.ingest_payload("a", first, 0.0)  # stale versions: nothing changes
    east = state.snapshot().records["east_mm"]
    assert np.array_equal(east, np.round([x.east_m * 1000 for x in moved]).astype(np.int32))


def test_newer_epoch_replaces_and_older_is_stale(trees):
    t, sp, sd = trees
    state = MeshState(MeshConfig(), CRC)
    state.ingest_payload("a", _message(trees, epoch=10), 0.0)
    state.ingest_payload("a", _message((t[:5], sp[:5], sd[:5]), epoch=20), 0.0)
    assert len(state.snapshot().records) == 5
    assert not state.ingest_payload("a", _message(trees, epoch=10), 0.0)
    assert state.rejected["stale_epoch"] == 1


def test_tombstone_removes_and_cannot_be_resurrected(trees):
    state = MeshState(MeshConfig(), CRC)
    state.ingest_payload("a", _message(trees, [3] * len(trees[0])), 0.0)
    tomb = wire.encode(0, 10, T0, 2, CRC, wire.tombstones([1], [4]))
    state.ingest_payload("a", tomb, 0.0)
    state.ingest_payload("a", _message(trees, [3] * len(trees[0])), 0.0)
    assert 1 not in state.snapshot().records["tree_id"]


def test_flood_origin_and_unit_checks(trees):
    cfg = MeshConfig(max_messages_per_s=10.0, burst_messages=20)
    state = MeshState(cfg, CRC)
    accepted = sum(state.ingest_payload("a", _message(trees, [k + 1] * len(trees[0])), 0.0)
                   for k in range(100))
    assert accepted == 20 and state.rejected["flood"] == 80
    assert state.ingest_payload("a", _message(trees, [500] * len(trees[0])), 2.0)  # refilled
    assert not state.ingest_payload("b", _message(trees, crc=CRC ^ 1), 0.0)
    assert state.rejected["origin_mismatch"] == 1
    assert not state.ingest_payload("x/y*", _message(trees), 0.0)
    assert state.rejected["bad_unit"] == 1
    assert sorted(state.units) == ["a"]


def test_too_many_trees_per_unit_are_capped(trees):
    state = MeshState(MeshConfig(max_trees_per_unit=10), CRC)
    state.ingest_payload("a", _message(trees), 0.0)
    assert len(state.snapshot().records) == 10
    assert state.rejected["too_many_trees"] == len(trees[0]) - 10
