"""Reading recordings linearly, complete or truncated, with one-line errors.

A recorder killed with SIGKILL leaves a file without summary or footer, and
possibly a half-written chunk at the end. :class:`RecordingScan` reads records
in file order and stops cleanly at the first unreadable record, remembering
where and why, so replay, report and recover work on such files too.
"""

from __future__ import annotations

import fnmatch
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from protocol.errors import UserError

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(UserError, ValueError):
    """The file is missing, not an MCAP file, or has no readable content (one line, user-facing)."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class RecordingScan:
    """One pass over a recording. Iterate :meth:`messages`; afterwards the fields describe the file."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    complete: bool = False
    """True if the file ended with a footer (the writer finished)."""
    stop_reason: str | None = None
    """Why reading stopped early (truncated or corrupt tail), else None."""
    good_bytes: int = 0
    """Offset just after the last record that was read completely."""
    size: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such file")
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            magic = fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise RecordingError(f"{self.path}: not an MCAP file (bad magic {magic[:8]!r})")

    def records(self, chunks: bool = False) -> Iterator[object]:
        """All records in file order (chunks opened unless ``chunks``); stops at a damaged tail."""
        with open(self.path, "rb") as fh:
            reader = StreamReader(fh, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 32)
            it = reader.records
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    # A clean end: the reader has consumed the closing magic after the footer too.
                    self.good_bytes = fh.tell()
                    break
                except (McapError, EOFError, struct.error, ValueError, OSError) as exc:
                    self.stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    break
                if isinstance(record, Chunk) and not chunks:
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # corrupt compressed data or CRC: stop at this chunk
                        self.stop_reason = f"damaged chunk: {type(exc).__name__}: {exc}"
                        break
                    self.good_bytes = fh.tell()
                    yield from inner
                    continue
                self.good_bytes = fh.tell()
                if isinstance(record, Footer):
                    self.complete = True
                yield record

    def messages(self, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order, optionally only topics matching any of the glob patterns."""
        for record in self.records():
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                channel = self.channels.get(record.channel_id)
                if channel is None:
                    continue
                if topics and not any(fnmatch.fnmatchcase(channel.topic, t) for t in topics):
                    continue
                schema = self.schemas.get(channel.schema_id)
                yield RecordedMessage(channel.topic, schema.name if schema else "", record.log_time,
                                      record.publish_time, record.sequence, record.data)

    @property
    def lost_bytes(self) -> int:
        return max(self.size - self.good_bytes, 0)

    def run_config(self) -> dict:
        """The ``run_config`` metadata with JSON values decoded."""
        out = {}
        for k, v in self.metadata.get("run_config", {}).items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        return out


def check_output_path(path: str | os.PathLike, source: str | os.PathLike) -> Path:
    out = Path(path)
    if out.resolve() == Path(source).resolve():
        raise RecordingError(f"{out}: output must differ from the input file")
    if out.is_dir():
        raise RecordingError(f"{out}: is a directory")
    return out
