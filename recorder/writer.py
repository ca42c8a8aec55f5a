"""A threaded MCAP writer for Zenoh traffic: the receive path only enqueues.

``submit()`` is called from Zenoh's receive thread and does no I/O: it appends
the payload to a queue bounded in bytes. A worker thread parses the headers
(publish time, sequence number), writes messages, compresses chunks, closes a
chunk at least every ``chunk_interval_s`` (so a killed recorder leaves a file
readable up to about that long before the kill), rotates files by time or
size, and writes decimated ``foxglove.RawImage`` previews of the PVA frames.

Nothing is dropped silently: when the queue is full (overload) or the disk
fails, messages are counted as dropped per channel, logged, written into the
file's ``recorder_summary`` metadata and returned in the summary.
"""

from __future__ import annotations

import collections
import enum
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel, ConfigDict, Field

from protocol.errors import ProtocolError
from recorder.channels import (
    FRAME,
    LIVELINESS,
    RAW_IMAGE,
    ChannelKind,
    PreviewEncoder,
    header_of,
    kind_of,
    preview_topic,
)

log = logging.getLogger("powerbeam.recorder")

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
"""MCAP's compression type of each :class:`Compression` value."""


class Compression(enum.StrEnum):
    """MCAP chunk compression."""

    NONE = "none"
    LZ4 = "lz4"
    ZSTD = "zstd"


class Overload(enum.StrEnum):
    """What the writer does when its queue is full."""

    BLOCK = "block"
    DROP = "drop"


class WriterConfig(BaseModel):
    """How the recording is written (frozen)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    compression: Compression = Compression.NONE
    """``none`` sustains ~3000 frames/s (256 KiB), zstd ~1000, lz4 ~1600 on 2 cores (docs/benchmarks.md)."""
    chunk_size: int = Field(4 * 1024 * 1024, ge=1)
    """Bytes after which a chunk is closed (whichever comes first with the interval)."""
    chunk_interval_s: float = Field(1.0, gt=0)
    """A chunk is closed at least this often: the crash-safety horizon."""
    preview_hz: float = Field(10.0, ge=0)
    """Rate of foxglove.RawImage previews of the PVA frames (0 = none)."""
    rotate_s: float | None = Field(None, gt=0)
    rotate_bytes: int | None = Field(None, ge=1)
    max_queue_bytes: int = Field(32 << 20, ge=1)
    """Queue bound (about 0.1 s of 256 KiB frames at 1 kHz): it bounds the crash horizon too."""
    overload: Overload = Overload.BLOCK
    """When the queue is full: ``block`` the receive thread (Zenoh then back-pressures the publishers, nothing
    is lost) for up to ``block_timeout_s``, then drop; or ``drop`` at once. Drops are always counted."""
    block_timeout_s: float = Field(5.0, ge=0)


@dataclass
class ChannelCount:
    messages: int = 0
    bytes: int = 0
    dropped: int = 0


@dataclass
class _Item:
    topic: str
    kind: ChannelKind
    data: bytes
    log_time: int
    publish_time: int | None = None
    sequence: int | None = None
    metadata: str | None = None
    """Set on queue entries that ask the worker to write a metadata record of this name."""


class RecordingWriter:
    """Records messages of one rig into MCAP file(s); thread-safe ``submit`` and ``close``."""

    def __init__(self, path: str | Path, config: WriterConfig | None = None, metadata: dict | None = None) -> None:
        self.config = config or WriterConfig()
        self.base_path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {k: dict(v) for k, v in (metadata or {}).items()}
        self.counts: dict[str, ChannelCount] = collections.defaultdict(ChannelCount)
        self.files: list[str] = []
        self.errors: list[str] = []
        self.chunks_flushed = 0
        self._queue: collections.deque[_Item] = collections.deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._failed = False
        self._started = time.monotonic()
        self._writer: Writer | None = None
        self._stream = None
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._file_started = 0.0
        self._last_preview_ns = 0
        self._previews = PreviewEncoder()
        self._unpreviewed = 0
        self._open_file()
        self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
        self._thread.start()

    # --- called from receive threads ---------------------------------------------------

    def submit(self, topic: str, data: bytes, log_time_ns: int, kind: ChannelKind | None = None) -> bool:
        """Queue one message; False (and counted as dropped) if the queue is full or the writer failed."""
        size = len(data)
        cfg = self.config
        with self._cond:
            if cfg.overload is Overload.BLOCK and not self._failed and self._queued_bytes + size > cfg.max_queue_bytes:
                deadline = time.monotonic() + cfg.block_timeout_s
                while self._queued_bytes + size > cfg.max_queue_bytes and self._queued_bytes and not self._failed:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            if self._failed or (self._queued_bytes and self._queued_bytes + size > cfg.max_queue_bytes):
                count = self.counts[topic]
                count.dropped += 1
                if count.dropped == 1 or count.dropped % 1000 == 0:
                    why = "writer failed" if self._failed else "queue full"
                    log.warning("recorder dropped %d message(s) on %s (%s)", count.dropped, topic, why)
                return False
            self._queue.append(_Item(topic, kind or kind_of(topic), data, log_time_ns))
            self._queued_bytes += size
            self._cond.notify()
        return True

    def submit_liveliness(self, topic: str, node: str, key: str, alive: bool, log_time_ns: int) -> bool:
        data = json.dumps({"node": node, "key": key, "alive": alive}).encode()
        return self.submit(topic, data, log_time_ns, LIVELINESS)

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """Add (or replace, for later files) a metadata record; written by the worker thread."""
        with self._cond:
            self.metadata[name] = {k: str(v) for k, v in values.items()}
            self._queue.append(_Item("", LIVELINESS, b"", 0, metadata=name))
            self._cond.notify()

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    # --- worker -------------------------------------------------------------------------

    def _open_file(self) -> None:
        index = len(self.files)
        if index == 0:
            path = self.base_path
        else:
            path = self.base_path.with_name(f"{self.base_path.stem}_{index:03d}{self.base_path.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(path, "wb")
        self._writer = Writer(
            self._stream, chunk_size=self.config.chunk_size, compression=COMPRESSIONS[self.config.compression]
        )
        self._writer.start(profile="", library="powerbeam")
        self._channel_ids.clear()
        self._schema_ids.clear()
        for name, values in self.metadata.items():
            self._writer.add_metadata(name, values)
        self.files.append(str(path))
        self._file_started = time.monotonic()

    def _close_file(self, final: bool) -> None:
        if self._writer is None:
            return
        if final:
            self._writer.add_metadata("recorder_summary", self._summary_strings())
        self._writer.finish()
        self._stream.close()
        self._writer = None

    def _channel(self, topic: str, kind: ChannelKind) -> int:
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = 0
            if kind.schema_encoding:
                sid = self._schema_ids.get(kind.name)
                if sid is None:
                    sid = self._writer.register_schema(kind.name, kind.schema_encoding, kind.schema_data)
                    self._schema_ids[kind.name] = sid
            cid = self._writer.register_channel(topic, kind.message_encoding, sid)
            self._channel_ids[topic] = cid
        return cid

    def _write(self, item: _Item) -> None:
        if item.metadata is not None:
            self._writer.add_metadata(item.metadata, self.metadata[item.metadata])
            return
        if item.publish_time is None:
            item.publish_time, item.sequence = header_of(item.kind, item.data)
        publish = item.publish_time or item.log_time
        self._writer.add_message(self._channel(item.topic, item.kind), item.log_time, item.data, publish,
                                 item.sequence or 0)
        count = self.counts[item.topic]
        count.messages += 1
        count.bytes += len(item.data)
        if item.kind is FRAME and self.config.preview_hz > 0:
            if item.log_time - self._last_preview_ns >= 1e9 / self.config.preview_hz:
                self._last_preview_ns = item.log_time
                self._write_preview(item, publish)

    def _write_preview(self, item: _Item, publish: int) -> None:
        try:
            frame = self._previews.decode(item.data)
        except ProtocolError as exc:  # on the frame key but not a frame: recorded as sent, without a preview
            if not self._unpreviewed:  # said once: a foreign publisher may send many
                self.errors.append(f"{item.topic}: payloads that are not frames get no preview (first: {exc})")
            self._unpreviewed += 1
            return
        topic = preview_topic(item.topic)
        self._writer.add_message(self._channel(topic, RAW_IMAGE), item.log_time,
                                 self._previews.image(frame.image, publish), publish, frame.seq & 0xFFFFFFFF)
        self.counts[topic].messages += 1

    def _work(self) -> None:
        cfg = self.config
        last_flush = time.monotonic()
        while True:
            with self._cond:
                if not self._queue and not self._closing:
                    self._cond.wait(timeout=cfg.chunk_interval_s / 2)
                batch = list(self._queue)
                self._queue.clear()
                closing = self._closing
            written = 0
            try:
                for item in batch:
                    if self._failed:
                        break
                    self._write(item)
                    written += 1
                    # Release queue space as we go, so blocked receivers resume early.
                    with self._cond:
                        self._queued_bytes -= len(item.data)
                        self._cond.notify_all()
                    now = time.monotonic()
                    if now - last_flush >= cfg.chunk_interval_s:
                        self._flush()
                        last_flush = now
                now = time.monotonic()
                if not self._failed and now - last_flush >= cfg.chunk_interval_s:
                    self._flush()
                    last_flush = now
                if not self._failed:
                    self._maybe_rotate(now)
            except OSError as exc:
                self._fail(f"recording failed: {exc}")
            if written < len(batch):
                self._count_dropped(batch[written:])
                with self._cond:
                    self._queued_bytes -= sum(len(i.data) for i in batch[written:])
                    self._cond.notify_all()
            if closing and not self._queue:
                break

    def _flush(self) -> None:
        self._writer.flush()
        self.chunks_flushed += 1
        if self.chunks_flushed % 10 == 0:
            _release_free_memory()

    def _maybe_rotate(self, now: float) -> None:
        cfg = self.config
        too_old = cfg.rotate_s is not None and now - self._file_started >= cfg.rotate_s
        too_big = cfg.rotate_bytes is not None and self._stream.tell() >= cfg.rotate_bytes
        if too_old or too_big:
            self._close_file(final=False)
            self._open_file()

    def _fail(self, message: str) -> None:
        log.error("%s; further messages are counted as dropped", message)
        self.errors.append(message)
        with self._cond:
            self._failed = True
            self._cond.notify_all()

    def _count_dropped(self, items: list[_Item]) -> None:
        for item in items:
            if item.metadata is None:
                self.counts[item.topic].dropped += 1

    # --- end ------------------------------------------------------------------------------

    def close(self) -> dict:
        """Drain the queue, finish the file (summary + index) and return the recording summary."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join()
        if not self._failed:
            try:
                self._close_file(final=True)
            except OSError as exc:
                self.errors.append(f"finishing the file failed: {exc}")
        return self.summary()

    def _summary_strings(self) -> dict[str, str]:
        s = self.summary()
        return {k: json.dumps(v) if not isinstance(v, str) else v for k, v in s.items()}

    def summary(self) -> dict:
        channels = {t: {"messages": c.messages, "bytes": c.bytes, "dropped": c.dropped} for t, c in self.counts.items()}
        return {
            "files": list(self.files),
            "messages": sum(c.messages for c in self.counts.values()),
            "bytes": sum(c.bytes for c in self.counts.values()),
            "dropped": sum(c.dropped for c in self.counts.values()),
            "channels": channels,
            "chunks_flushed": self.chunks_flushed,
            "errors": list(self.errors),
            "duration_s": time.monotonic() - self._started,
        }


def _release_free_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``).

    Payloads are allocated on Zenoh's receive thread and freed on the writer thread; glibc
    keeps such freed memory in per-thread arenas, so without trimming the resident size
    creeps up over a long recording although nothing is held.
    """
    global _libc
    if _libc is None:
        try:
            import ctypes

            _libc = ctypes.CDLL("libc.so.6")
        except OSError:
            _libc = False
    if _libc:
        _libc.malloc_trim(0)


_libc = None


def metadata_strings(values: dict) -> dict[str, str]:
    """An MCAP metadata record's values (strings only): strings as they are, anything else as JSON.

    ``RecordingScan.run_config`` decodes them back."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


def software_versions() -> dict[str, str]:
    """Versions of powerbeam and its core libraries, for the recording's metadata."""
    import platform
    from importlib import metadata as md

    out = {"python": platform.python_version(), "host": platform.node(), "pid": str(os.getpid())}
    for dist in ("powerbeam", "eclipse-zenoh", "mcap", "protobuf", "numpy", "torch", "pyfftw"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "not installed"
    return out
