"""Recorder -> reader -> replay: every message back, bit-exact, in order, deterministically."""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

from rawstreams import mixed_stream

from drivers.messages import LidarPacket, NmeaSentence
from edge.config import ReplayConfig
from edge.pipeline.config import EdgeConfig
from edge.recording import Recorder, ReplayStats, iter_raw, replay
from edge.recording.layout import ATTACHMENT_CONFIG, ATTACHMENT_RIG

RIG = '[lidar]\nmodel = "VLP-16"\nxyz = [0.25, 0.0, 1.05]\nrpy_deg = [0.0, 0.0, 0.0]\n'


def record(path: Path, msgs, **kw) -> None:
    with Recorder(path, rig_toml=RIG, config_toml=EdgeConfig().to_toml(), **kw) as rec:
        for m in msgs:
            rec.push(m)


def test_round_trip_is_bit_exact_and_ordered(tmp_path: Path) -> None:
    msgs = mixed_stream()
    path = tmp_path / "rec.mcap"
    record(path, msgs)
    stats = ReplayStats()
    back = list(iter_raw(path, stats=stats))
    assert back == msgs  # dataclass equality: every stamp and every payload byte
    assert stats.damage == [] and stats.late == 0
    assert stats.contents.attachments[ATTACHMENT_RIG].decode() == RIG
    assert "[recording]" in stats.contents.attachments[ATTACHMENT_CONFIG].decode()


def test_out_of_order_pushes_come_back_in_log_time_order(tmp_path: Path) -> None:
    msgs = mixed_stream(seconds=2.0, seed=3)
    # threads race: swap neighbours a few ms apart, as driver threads sharing a recorder do
    shuffled = list(msgs)
    for i in range(0, len(shuffled) - 1, 3):
        shuffled[i], shuffled[i + 1] = shuffled[i + 1], shuffled[i]
    path = tmp_path / "rec.mcap"
    record(path, shuffled)
    back = list(iter_raw(path))
    assert [m.host_ns for m in back] == sorted(m.host_ns for m in msgs)
    assert sorted(back, key=lambda m: (m.host_ns, repr(m))) == sorted(
        msgs, key=lambda m: (m.host_ns, repr(m))
    )


def test_messages_beyond_the_reorder_window_are_counted_late(tmp_path: Path) -> None:
    t = 1_780_000_000_000_000_000
    msgs = [NmeaSentence(t + i * 10**9, t, b"$A") for i in range(5)]
    msgs.append(NmeaSentence(t, t, b"$LATE"))  # 4 s late, window 2 s
    path = tmp_path / "rec.mcap"
    record(path, msgs)
    stats = ReplayStats()
    back = list(iter_raw(path, config=ReplayConfig(reorder_window_s=2.0), stats=stats))
    assert len(back) == 6 and stats.late == 1


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for m in iter_raw(path):
        h.update(pickle.dumps((type(m).__name__, m)))
    return h.hexdigest()


def test_two_replays_give_identical_streams(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    record(path, mixed_stream(seed=7))
    assert _digest(path) == _digest(path)


def test_same_messages_give_a_byte_identical_file(tmp_path: Path) -> None:
    msgs = mixed_stream(seconds=2.0, seed=11)
    record(tmp_path / "a.mcap", msgs)
    record(tmp_path / "b.mcap", msgs)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_replay_feeds_the_sink_interface(tmp_path: Path) -> None:
    msgs = mixed_stream(seconds=1.0, seed=5)
    path = tmp_path / "rec.mcap"
    record(path, msgs)

    class Collect:
        def __init__(self) -> None:
            self.got: list = []

        def push(self, msg) -> None:
            self.got.append(msg)

    sink = Collect()
    stats = replay(path, sink, progress=False)
    assert sink.got == msgs
    assert stats.total == len(msgs)
    assert stats.delivered["/velodyne/packets"] == sum(
        isinstance(m, LidarPacket) and m.port == 2368 for m in msgs
    )
