"""Reading MCAP files record by record, recovering what precedes any damage.

The reader walks the data section itself instead of trusting the summary, so a file cut short
(a recorder killed with SIGKILL, a full disk, a copy interrupted) still yields every complete
chunk before the cut. Each top-level record's length is checked against the file size before it is
read, and each chunk's CRC is verified: a truncated tail ends the scan, a corrupt chunk in the
middle costs that chunk only. What was lost is reported in :attr:`RecordingReader.damage`.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import CRCValidationError, lz4, zstandard

from edge.errors import RecordingError

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")


@dataclass(frozen=True)
class Damage:
    """One damaged region of a recording."""

    offset: int  # byte offset of the first unusable record
    length: int  # bytes that could not be used
    reason: str
    last_good_log_ns: int | None  # log time of the last message recovered before the damage

    def describe(self, path: Path | str) -> str:
        until = ""
        if self.last_good_log_ns is not None:
            until = f"; messages up to log time {self.last_good_log_ns} ns recovered"
        return f"{path}: {self.reason} at byte {self.offset}: {self.length} bytes lost{until}"


@dataclass
class RecordingContents:
    """What the scan has met so far besides messages."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # the data section ended properly (DataEnd or Footer seen)


class RecordingReader:
    """Sequential reader of one MCAP file (ours or foreign)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open ({exc.strerror or exc})") from exc
        self.size = self.path.stat().st_size
        magic = self._file.read(len(MAGIC))
        if magic != MAGIC:
            self._file.close()
            raise RecordingError(
                f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes); "
                "give a recording written by edge or by ros2 bag with the mcap storage plugin"
            )
        self.contents = RecordingContents()
        self.damage: list[Damage] = []
        self.bytes_read = len(MAGIC)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def prelude(self) -> RecordingContents:
        """Read the records before the first chunk or message (header, attachments, metadata:
        where edge puts the rig and the config) without consuming the data section."""
        start = self._file.tell()
        while True:
            head = self._file.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                break
            opcode, length = _RECORD_HEAD.unpack(head)
            if opcode in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.DATA_END, Opcode.FOOTER):
                break
            if self._file.tell() + length > self.size:
                break
            body = self._file.read(length)
            try:
                for record in self._parse(opcode, body):
                    self._note(record)
            except Exception:  # reported when messages() reaches it
                break
        self._file.seek(start)
        return self.contents

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """Every message of the data section in file order, with its channel. Damage is recorded
        in :attr:`damage` (and logged) instead of raised.

        The next record is read and parsed (a chunk decompressed: zstd releases the GIL) on a
        read-ahead thread while the messages of the current one are consumed; damage is still
        recorded in file order, when the scan reaches it."""
        last_log: int | None = None
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-read") as pool:
            ahead = self._read_ahead(pool)
            while True:
                record, future = ahead
                if record is None:  # the end of a complete file
                    return
                if isinstance(record, Damage):
                    self._damaged(record.offset, record.length, record.reason, last_log)
                    return
                offset, end, opcode = record
                self.bytes_read = end
                if opcode == Opcode.FOOTER or opcode == Opcode.DATA_END:
                    self.contents.complete = True
                    return
                ahead = self._read_ahead(pool)
                try:
                    records = future.result()
                except Exception as exc:  # corrupt record: costs this record, not the file
                    self._damaged(offset, end - offset, f"corrupt record ({exc})", last_log)
                    continue
                for rec in records:
                    if isinstance(rec, Message):
                        channel = self.contents.channels.get(rec.channel_id)
                        if channel is None:
                            continue
                        last_log = rec.log_time
                        yield channel, rec
                    else:
                        self._note(rec)

    def _read_ahead(self, pool: ThreadPoolExecutor
                    ) -> tuple[tuple[int, int, int] | Damage | None, Future | None]:
        """The next top-level record, (offset, end, opcode), with its parsing started on
        ``pool``; a Damage where the scan stops short; None at the end of a complete file."""
        offset = self._file.tell()
        head = self._file.read(_RECORD_HEAD.size)
        if len(head) == 0:
            if self.contents.complete:
                return None, None
            return Damage(offset, 0, "file ends without a footer", None), None
        if len(head) < _RECORD_HEAD.size:
            return Damage(offset, self.size - offset, "truncated record header", None), None
        opcode, length = _RECORD_HEAD.unpack(head)
        end = offset + _RECORD_HEAD.size + length
        if end > self.size:
            return Damage(offset, self.size - offset, "truncated record", None), None
        if opcode == Opcode.FOOTER or opcode == Opcode.DATA_END:
            return (offset, end, opcode), None
        body = self._file.read(length)
        return (offset, end, opcode), pool.submit(self._parse, opcode, body)

    def _parse(self, opcode: int, body: bytes) -> list[object]:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.CHUNK:
            return _chunk_records(Chunk.read(stream))
        if opcode == Opcode.MESSAGE:
            return [Message.read(stream, len(body))]
        reader = _TOP_LEVEL.get(opcode)
        return [] if reader is None else [reader(stream)]

    def _note(self, record: object) -> None:
        c = self.contents
        if isinstance(record, Schema):
            c.schemas[record.id] = record
        elif isinstance(record, Channel):
            c.channels[record.id] = record
        elif isinstance(record, Attachment):
            c.attachments[record.name] = bytes(record.data)
        elif isinstance(record, Metadata):
            c.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Header):
            c.header = record

    def schema_of(self, channel: Channel) -> Schema | None:
        return self.contents.schemas.get(channel.schema_id)

    def _damaged(self, offset: int, length: int, reason: str, last_log: int | None) -> None:
        damage = Damage(offset, length, reason, last_log)
        self.damage.append(damage)
        log.warning(damage.describe(self.path))


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and CRC-checked (mcap's get_chunk_data_stream)."""
    if chunk.compression == "zstd":
        if zstandard is None:
            raise UnsupportedCompressionError("zstandard")
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        if lz4 is None:
            raise UnsupportedCompressionError("lz4")
        data = lz4.decompress(chunk.data)
    else:
        data = bytes(chunk.data)
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    return data


def _chunk_records(chunk: Chunk) -> list[object]:
    """The channel, schema and message records of a chunk, in order (mcap's breakup_chunk with
    CRC validation, messages read with one struct call each). A record running past the
    chunk's end raises (the chunk is then lost, as with mcap's reader)."""
    data = _chunk_data(chunk)
    out: list[object] = []
    off, end = 0, len(data)
    head, msg_head = _RECORD_HEAD, _MESSAGE_HEAD
    while off < end:
        opcode, length = head.unpack_from(data, off)
        start = off + head.size
        off = start + length
        if off > end:
            raise RecordingError(f"a chunk record of {length} bytes runs past the chunk's end")
        if opcode == Opcode.MESSAGE:
            if length < msg_head.size:
                raise RecordingError(f"a message record of {length} bytes")
            channel_id, sequence, log_time, publish_time = msg_head.unpack_from(data, start)
            out.append(Message(channel_id=channel_id, log_time=log_time,
                               data=data[start + msg_head.size : off],
                               publish_time=publish_time, sequence=sequence))
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            stream = ReadDataStream(io.BytesIO(data[start:off]))
            out.append(Channel.read(stream) if opcode == Opcode.CHANNEL else Schema.read(stream))
    return out


_TOP_LEVEL = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.METADATA: Metadata.read,
}
