"""The replay engine: a recording back into the RawSink interface the live drivers feed.

Streams are merged in log-time (host receive) order through a bounded reorder buffer, so a replay
delivers the same sequence every time (ties keep file order) and runs exactly the code a live run
runs. Recordings from elsewhere (rosbag2 MCAP with the standard types) go through a topic map.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import sys
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from drivers.messages import RawMessage, RawSink
from edge.config import ReplayConfig
from edge.errors import RecordingError
from edge.recording import fastcdr, layout
from edge.recording import schemas as s
from edge.recording.reader import Damage, RecordingContents, RecordingReader

log = logging.getLogger(__name__)

#: stream kind of the topic map -> the schemas that can carry it
KIND_SCHEMAS: dict[str, frozenset[str]] = {
    "lidar": frozenset({s.VELODYNE_PACKET, s.VELODYNE_SCAN, s.UDP_PACKET}),
    "camera": frozenset({s.COMPRESSED_IMAGE}),
    "camera_info": frozenset({s.CAMERA_INFO}),
    "nmea": frozenset({s.NMEA_SENTENCE}),
    "xbus": frozenset({s.XBUS_FRAME}),
}


@dataclass
class ReplayStats:
    """What a replay delivered and what it passed over."""

    delivered: Counter[str] = field(default_factory=Counter)  # topic -> raw messages
    skipped: dict[str, str] = field(default_factory=dict)  # topic -> reason
    undecodable: Counter[str] = field(default_factory=Counter)  # topic -> messages
    late: int = 0  # messages older than the reorder window allowed (delivered anyway)
    damage: list[Damage] = field(default_factory=list)
    contents: RecordingContents | None = None

    @property
    def total(self) -> int:
        return sum(self.delivered.values())


class _TopicRouter:
    """Decides per channel whether and how its messages become raw messages."""

    def __init__(self, topic_map: Mapping[str, str], stats: ReplayStats) -> None:
        for topic, kind in topic_map.items():
            if kind not in KIND_SCHEMAS:
                kinds = ", ".join(KIND_SCHEMAS)
                raise RecordingError(f"topic map: '{topic}' has unknown kind '{kind}' ({kinds})")
        self._map = dict(topic_map)
        self._stats = stats
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self._fast: dict[int, fastcdr.FastDecoder | None] = {}
        self._factory = DecoderFactory()

    def fast(self, channel: Channel, schema: Schema) -> fastcdr.FastDecoder | None:
        """The direct decoder of a channel with one of edge's own schemas (else None)."""
        if channel.id not in self._fast:
            self._fast[channel.id] = fastcdr.decoder_for(
                schema.name, schema.encoding, schema.data, channel.message_encoding)
        return self._fast[channel.id]

    def decoder(self, channel: Channel, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if channel.id in self._decoders:
            return self._decoders[channel.id]
        decoder = None
        reason = self._reject(channel, schema)
        if reason is None and schema is not None:
            decoder = self._factory.decoder_for(channel.message_encoding, schema)
            if decoder is None:
                reason = f"no decoder for encoding '{channel.message_encoding}'"
        if reason is not None:
            self._stats.skipped[channel.topic] = reason
            log.info("replay skips %s: %s", channel.topic, reason)
        self._decoders[channel.id] = decoder
        return decoder

    def _reject(self, channel: Channel, schema: Schema | None) -> str | None:
        name = schema.name if schema is not None else ""
        if self._map:
            kind = self._map.get(channel.topic)
            if kind is None:
                return "not in the topic map"
            if name not in KIND_SCHEMAS[kind]:
                return f"type {name or '(none)'} cannot carry '{kind}'"
            return None
        if name not in layout.REPLAYABLE_SCHEMAS:
            return f"type {name or '(no schema)'} is not a raw sensor stream edge replays"
        return None


def iter_raw(
    path: str | Path,
    *,
    config: ReplayConfig | None = None,
    stats: ReplayStats | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> Iterator[RawMessage]:
    """Raw messages of a recording in log-time order (ties in file order).

    ``stats`` (if given) is filled as the replay goes; ``on_progress(bytes_read, total)`` is
    called now and then. Damage is logged and recorded in ``stats.damage``, never raised: a
    truncated recording replays up to the damage.
    """
    config = config or ReplayConfig()
    stats = stats if stats is not None else ReplayStats()
    window_ns = int(config.reorder_window_s * 1e9)
    router = _TopicRouter(config.topics, stats)
    camera = layout.CameraState()
    heap: list[tuple[int, int, RawMessage]] = []
    order = itertools.count()
    newest = None
    last_out: int | None = None
    with RecordingReader(path) as reader:
        stats.contents = reader.prelude()
        stats.damage = reader.damage
        for n, (channel, message) in enumerate(reader.messages()):
            schema = reader.schema_of(channel)
            decode = router.decoder(channel, schema)
            if decode is None or schema is None:
                continue
            fast = router.fast(channel, schema)
            try:
                raws = None if fast is None else fast(message.data, message.log_time)
                if raws is None:
                    raws = layout.from_ros(schema.name, decode(message.data), message.log_time,
                                           camera)
            except Exception as exc:  # a corrupt message costs that message
                stats.undecodable[channel.topic] += 1
                log.debug("undecodable message on %s: %s", channel.topic, exc)
                continue
            for raw in raws:
                stats.delivered[channel.topic] += 1
                heapq.heappush(heap, (raw.host_ns, next(order), raw))
                newest = raw.host_ns if newest is None else max(newest, raw.host_ns)
            while heap and heap[0][0] <= newest - window_ns:
                last_out = _emit_time(heap[0][0], last_out, stats)
                yield heapq.heappop(heap)[2]
            if on_progress is not None and n % 512 == 0:
                on_progress(reader.bytes_read, reader.size)
        while heap:
            last_out = _emit_time(heap[0][0], last_out, stats)
            yield heapq.heappop(heap)[2]
        if on_progress is not None:
            on_progress(reader.size, reader.size)


def _emit_time(t: int, last_out: int | None, stats: ReplayStats) -> int:
    if last_out is not None and t < last_out:
        stats.late += 1
        return last_out
    return t


def replay(
    path: str | Path,
    sink: RawSink,
    *,
    config: ReplayConfig | None = None,
    progress: bool | None = None,
) -> ReplayStats:
    """Push every raw message of ``path`` into ``sink``, in log-time order. A progress bar is
    shown on a terminal (``progress=None``: when stderr is a TTY)."""
    stats = ReplayStats()
    show = sys.stderr.isatty() if progress is None else progress
    if not show:
        for msg in iter_raw(path, config=config, stats=stats):
            sink.push(msg)
        return stats
    from rich.progress import BarColumn, DownloadColumn, Progress, TimeRemainingColumn

    columns = ("[progress.description]{task.description}", BarColumn(), DownloadColumn())
    with Progress(*columns, TimeRemainingColumn(), transient=True) as bar:
        task = bar.add_task(f"replay {Path(path).name}", total=Path(path).stat().st_size)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        for msg in iter_raw(path, config=config, stats=stats, on_progress=advance):
            sink.push(msg)
    return stats
