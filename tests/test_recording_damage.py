"""Damaged recordings: a cut or a corrupt chunk costs what it hit, never what came before."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from rawstreams import mixed_stream

from edge.config import RecordingConfig
from edge.recording import Recorder, RecordingReader, ReplayStats, iter_raw


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("rec") / "intact.mcap"
    with Recorder(path, rig_toml="[lidar]\n") as rec:
        for m in mixed_stream(seconds=6.0, seed=1):
            rec.push(m)
    with RecordingReader(path) as reader:
        in_file_order = [(c.topic, m.log_time, m.data) for c, m in reader.messages()]
    return path, in_file_order


def _messages_in_complete_chunks(path: Path, cut: int) -> int:
    """Messages in the chunks that lie wholly before ``cut``, counted through the mcap
    library's own index (independent of edge's reader)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        n = 0
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length <= cut:
                f.seek(index.chunk_start_offset)
                assert f.read(1)[0] == Opcode.CHUNK
                f.read(8)
                chunk = Chunk.read(ReadDataStream(f))
                n += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
    return n


def test_chunks_span_about_one_second(intact) -> None:
    path, _ = intact
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in chunks]
    assert len(chunks) >= 5
    assert max(spans) < RecordingConfig().chunk_seconds


@pytest.mark.parametrize("fraction", np.random.default_rng(42).uniform(0.02, 0.98, 8).round(4))
def test_cut_recording_replays_up_to_the_damage(intact, tmp_path, caplog, fraction) -> None:
    path, in_file_order = intact
    data = path.read_bytes()
    cut = int(len(data) * fraction)
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(data[:cut])
    expected = _messages_in_complete_chunks(path, cut)
    with caplog.at_level(logging.WARNING), RecordingReader(damaged) as reader:
        got = [(c.topic, m.log_time, m.data) for c, m in reader.messages()]
    assert got == in_file_order[:expected]
    assert len(reader.damage) == 1
    damage = reader.damage[0]
    assert damage.offset + damage.length == cut and damage.length > 0
    assert f"{damage.length} bytes lost" in caplog.text
    # and the replay engine delivers exactly those, in log-time order
    stats = ReplayStats()
    assert len(list(iter_raw(damaged, stats=stats))) == stats.total
    assert stats.damage and stats.contents.attachments["rig.toml"] == b"[lidar]\n"


def test_corrupt_chunk_costs_that_chunk_only(intact, tmp_path, caplog) -> None:
    path, in_file_order = intact
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    victim = chunks[2]
    data = bytearray(path.read_bytes())
    data[victim.chunk_start_offset + victim.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    before = _messages_in_complete_chunks(path, victim.chunk_start_offset)
    upto = _messages_in_complete_chunks(path, victim.chunk_start_offset + victim.chunk_length)
    with caplog.at_level(logging.WARNING), RecordingReader(bad) as reader:
        got = [(c.topic, m.log_time, m.data) for c, m in reader.messages()]
    assert got == in_file_order[:before] + in_file_order[upto:]
    assert [d.offset for d in reader.damage] == [victim.chunk_start_offset]
    assert "corrupt record" in caplog.text


CHILD = textwrap.dedent(
    """
    import sys
    from drivers.messages import LidarPacket
    from edge.recording import Recorder
    rec = Recorder(sys.argv[1])
    t0 = 1_780_000_000_000_000_000
    i = 0
    while True:
        rec.push(LidarPacket(t0 + i * 1_000_000, t0, bytes(1206)))
        i += 1
        if i % 100 == 0:
            print(i, flush=True)
    """
)


def test_sigkill_loses_at_most_about_one_second(tmp_path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True
    )
    reported = 0
    assert child.stdout is not None
    while reported < 5000:  # 5 s of log time pushed
        reported = int(child.stdout.readline())
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    with RecordingReader(path) as reader:
        last = max(m.log_time for _, m in reader.messages())
    t0 = 1_780_000_000_000_000_000
    pushed_until = t0 + (reported - 1) * 1_000_000
    lost_s = (pushed_until - last) / 1e9
    assert lost_s <= RecordingConfig().chunk_seconds + 0.001
    assert reader.damage  # no footer: the reader says so
