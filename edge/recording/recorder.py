"""The Recorder: raw messages to MCAP, chunked, compressed, crash tolerant.

Payloads are written exactly as they came off the wire, as ROS 2 messages (CDR) on the topics of
:mod:`edge.recording.layout`. The rig and the effective config are attachments written first,
so even a file cut short keeps them.

Crash tolerance: a chunk is closed and written to the OS once it spans ``chunk_seconds`` of log
time (or ``chunk_bytes``), so a process killed with SIGKILL loses at most the open chunk, about
``chunk_seconds`` of data; :class:`edge.recording.reader.RecordingReader` recovers every complete
chunk of a damaged file. Chunking follows log time, not the wall clock, so the same messages give
a byte-identical file.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from drivers.messages import RawMessage
from edge import __version__
from edge.config import RecordingConfig
from edge.recording import fastcdr, layout
from edge.recording.schemas import DEFINITIONS

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class Recorder:
    """Writes raw messages to one MCAP file. Thread-safe: driver threads may share it.

    ``push`` accepts messages in any order; the log time of each is its ``host_ns``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rig_toml: str | None = None,
        config_toml: str | None = None,
        metadata: dict[str, str] | None = None,
        config: RecordingConfig | None = None,
    ) -> None:
        self.path = Path(path)
        self._config = config or RecordingConfig()
        self._chunk_ns = int(self._config.chunk_seconds * 1e9)
        self._lock = threading.Lock()
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(
            self._file,
            chunk_size=self._config.chunk_bytes,
            compression=_COMPRESSION[self._config.compression],
        )
        self._writer.start(profile="ros2", library=f"edge {__version__}")
        self._channels: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._chunk_start_ns: int | None = None
        self._sequence = 0
        self.messages_written = 0
        self._closed = False
        meta = {"format_version": layout.FORMAT_VERSION, "writer": f"edge {__version__}"}
        self._writer.add_metadata(layout.METADATA_NAME, meta | (metadata or {}))
        for name, text in (
            (layout.ATTACHMENT_RIG, rig_toml),
            (layout.ATTACHMENT_CONFIG, config_toml),
        ):
            if text is not None:
                self._writer.add_attachment(0, 0, name, "application/toml", text.encode())
        self._flush_to_os()

    def _channel(self, topic: str) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            schema_name = layout.TOPIC_SCHEMAS[topic]
            text = DEFINITIONS[schema_name]
            schema_id = self._writer.register_schema(schema_name, "ros2msg", text.encode())
            channel_id = self._writer.register_channel(topic, "cdr", schema_id)
            self._channels[topic] = channel_id
            self._encoders[topic] = (fastcdr.ENCODERS.get(schema_name)
                                     or serialize_dynamic(schema_name, text)[schema_name])
        return channel_id

    def push(self, msg: RawMessage) -> None:
        """Record one raw message (RawSink)."""
        entries = layout.to_ros(msg)
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: recorder is closed")
            if self._chunk_start_ns is None:
                self._chunk_start_ns = msg.host_ns
            elif abs(msg.host_ns - self._chunk_start_ns) >= self._chunk_ns:
                self._close_chunk()
                self._chunk_start_ns = msg.host_ns
            for topic, ros in entries:
                channel_id = self._channel(topic)
                self._writer.add_message(
                    channel_id,
                    log_time=msg.host_ns,
                    data=self._encoders[topic](ros),
                    publish_time=msg.host_ns,
                    sequence=self._sequence,
                )
                self._sequence = (self._sequence + 1) & 0xFFFFFFFF
            self.messages_written += 1

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far (whole chunks; the open chunk is not counted): what a
        size-based rotation (the daemon's) compares with its limit."""
        with self._lock:
            return self._file.tell() if not self._closed else self.path.stat().st_size

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS now (the daemon calls this when its streams
        go quiet, so idle periods lose nothing)."""
        with self._lock:
            if not self._closed:
                self._close_chunk()

    def _close_chunk(self) -> None:
        self._writer.flush()
        self._flush_to_os()

    def _flush_to_os(self) -> None:
        self._file.flush()
        if self._config.fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Write the index and summary and close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
