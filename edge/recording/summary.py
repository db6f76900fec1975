"""What a recording holds (channels, counts, time span, rig), for ``edge info``.

Uses the MCAP summary when the file has an intact one, else scans the data section (which also
works on files cut short, and says what was lost).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Schema

from edge.recording.layout import ATTACHMENT_RIG
from edge.recording.reader import Damage, RecordingReader


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema: str
    encoding: str
    messages: int


@dataclass
class RecordingInfo:
    path: Path
    size: int
    library: str = ""
    profile: str = ""
    channels: list[ChannelInfo] = field(default_factory=list)
    start_ns: int | None = None
    end_ns: int | None = None
    attachments: dict[str, int] = field(default_factory=dict)  # name -> bytes
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    rig_toml: str | None = None
    from_summary: bool = False
    damage: list[Damage] = field(default_factory=list)

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels)


def inspect(path: str | Path) -> RecordingInfo:
    """Describe the recording at ``path``; raises RecordingError if it is not a readable MCAP."""
    with RecordingReader(path) as reader:
        contents = reader.prelude()
        info = RecordingInfo(Path(path), reader.size)
        if not _from_summary(info):
            counts: dict[int, int] = {}
            for channel, message in reader.messages():
                counts[channel.id] = counts.get(channel.id, 0) + 1
                t = message.log_time
                info.start_ns = t if info.start_ns is None else min(info.start_ns, t)
                info.end_ns = t if info.end_ns is None else max(info.end_ns, t)
            info.channels = _channels(contents.channels, contents.schemas, counts)
            info.damage = list(reader.damage)
        if contents.header is not None:
            info.library, info.profile = contents.header.library, contents.header.profile
        info.metadata.update(contents.metadata)
        for name, data in contents.attachments.items():
            info.attachments.setdefault(name, len(data))
        rig = contents.attachments.get(ATTACHMENT_RIG)
        if rig is not None:
            info.rig_toml = rig.decode("utf-8", errors="replace")
    return info


def _channels(
    channels: Mapping[int, Channel], schemas: Mapping[int, Schema], counts: Mapping[int, int]
) -> list[ChannelInfo]:
    """One ChannelInfo per channel, in channel-id order."""
    out = []
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        name = schema.name if schema else ""
        out.append(ChannelInfo(channel.topic, name, channel.message_encoding, counts.get(cid, 0)))
    return out


def _from_summary(info: RecordingInfo) -> bool:
    try:
        with open(info.path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return False
            stats = summary.statistics
            info.channels = _channels(
                summary.channels, summary.schemas, stats.channel_message_counts
            )
            if stats.message_count:
                info.start_ns, info.end_ns = stats.message_start_time, stats.message_end_time
            for index in summary.attachment_indexes:
                info.attachments[index.name] = index.data_size
            for index in summary.metadata_indexes:
                info.metadata.setdefault(index.name, {})
            info.from_summary = True
            return True
    except (McapError, OSError, ValueError, EOFError, KeyError):
        info.channels.clear()
        info.attachments.clear()
        return False
