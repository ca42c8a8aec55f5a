"""Recovery compared by content (recorder/recover.py): after a cut or corruption at several places, the recovered
file's messages are byte-equal to a prefix of what was written, and every complete chunk before the damage is
kept; and the writer's overload policies with a stalled disk. No Zenoh: the writer is fed directly."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from recorder.reading import RecordingScan
from recorder.recover import recover
from recorder.writer import RecordingWriter, WriterConfig

TOPIC = "powerbeam/sim/data"  # an opaque channel: the payloads are stored as given


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """400 distinct payloads of 1-3 KiB in 32 KiB chunks (about 25 chunks), and the chunks' byte ranges."""
    path = tmp_path_factory.mktemp("recover") / "full.mcap"
    rng = np.random.default_rng(5)
    payloads = [i.to_bytes(4, "little") + rng.bytes(int(rng.integers(1024, 3072))) for i in range(400)]
    writer = RecordingWriter(path, WriterConfig(chunk_size=32 * 1024, chunk_interval_s=3600, preview_hz=0))
    for i, data in enumerate(payloads):
        assert writer.submit(TOPIC, data, 1_000_000 * (i + 1))
    writer.close()
    chunks = []
    with open(path, "rb") as fh:
        for record in make_reader(fh).get_summary().chunk_indexes:
            chunks.append((record.chunk_start_offset, record.chunk_start_offset + record.chunk_length,
                           record.message_end_time))
    assert len(chunks) >= 10
    return path, payloads, chunks


def _recovered(source, tmp_path) -> tuple[dict, list[bytes]]:
    target = tmp_path / "fixed.mcap"
    result = recover(source, target)
    scan = RecordingScan(target)
    data = [m.data for m in scan.messages([TOPIC])]
    assert scan.complete and result["messages"] >= len(data)
    return result, data


def _messages_before(chunks, offset: int) -> int:
    """Messages in the chunks that end at or before ``offset`` (log times are 1 ms x index)."""
    ends = [end_time for _, end, end_time in chunks if end <= offset]
    return int(max(ends) // 1_000_000) if ends else 0


def test_a_complete_file_has_no_lost_bytes(recording):
    """Every byte of a complete recording is read, the closing magic included (it was reported lost)."""
    path, payloads, _ = recording
    scan = RecordingScan(path)
    assert len(list(scan.messages([TOPIC]))) == len(payloads)
    assert scan.complete and scan.lost_bytes == 0 and scan.good_bytes == path.stat().st_size


@pytest.mark.parametrize("where", ["mid-chunk", "chunk-boundary", "zero-tail", "corrupt-middle"])
def test_recovered_messages_are_the_written_prefix(recording, tmp_path, where):
    path, payloads, chunks = recording
    data = bytearray(path.read_bytes())
    k = len(chunks) // 2
    start, end, _ = chunks[k]
    if where == "mid-chunk":
        damaged, kept = data[: (start + end) // 2], _messages_before(chunks, start)
    elif where == "chunk-boundary":
        damaged, kept = data[:end], _messages_before(chunks, end)
    elif where == "zero-tail":  # a crash that left preallocated blocks: the file keeps its size, the tail is zero
        damaged = data[:start] + bytes(len(data) - start)
        kept = _messages_before(chunks, start)
    else:  # one flipped byte inside a middle chunk's records: its CRC no longer matches
        damaged = bytearray(data)
        damaged[(start + end) // 2] ^= 0xFF
        kept = _messages_before(chunks, start)
    source = tmp_path / "damaged.mcap"
    source.write_bytes(bytes(damaged))
    result, recovered = _recovered(source, tmp_path)
    assert not result["source_complete"]
    # A cut just after a chunk ends on a record boundary: nothing partial to lose, only the unwritten rest.
    assert (result["lost_bytes"] == 0) if where == "chunk-boundary" else (result["lost_bytes"] > 0)
    assert len(recovered) == kept > 0
    assert recovered == payloads[:kept]  # byte-equal, in order: nothing altered, nothing invented


def test_a_complete_file_recovers_every_message(recording, tmp_path):
    path, payloads, chunks = recording
    result, recovered = _recovered(path, tmp_path)
    assert result["source_complete"] and recovered == payloads


def _stalled_writer(path, **config) -> tuple[RecordingWriter, threading.Event]:
    """A writer whose disk stalls until the returned event is set (every write waits on it)."""
    writer = RecordingWriter(path, WriterConfig(preview_hz=0, **config))
    gate, write = threading.Event(), writer._write
    writer._write = lambda item: (gate.wait(), write(item))[1]
    return writer, gate


def test_default_overload_blocks_then_drops_after_the_stated_time(tmp_path):
    """docs/reliability.md: a full queue blocks the receiver (nothing lost while the disk catches up) and drops
    only after block_timeout_s (5 s by default), counting the drop."""
    defaults = WriterConfig()
    assert defaults.overload == "block" and defaults.block_timeout_s == 5.0
    writer, gate = _stalled_writer(tmp_path / "o.mcap", max_queue_bytes=10_000, block_timeout_s=0.3)
    m = [bytes([i]) * 4000 for i in range(4)]
    assert writer.submit(TOPIC, m[0], 1) and writer.submit(TOPIC, m[1], 2)  # 8000 of 10000 queued
    t0 = time.monotonic()
    assert not writer.submit(TOPIC, m[2], 3)  # would exceed the bound: blocks for the timeout, then drops
    assert time.monotonic() - t0 >= 0.3
    # Blocked, then released by the disk catching up: accepted, not dropped.
    threading.Timer(0.1, gate.set).start()
    t0 = time.monotonic()
    assert writer.submit(TOPIC, m[3], 4)
    assert time.monotonic() - t0 >= 0.09
    summary = writer.close()
    assert writer.counts[TOPIC].messages == 3 and writer.counts[TOPIC].dropped == 1, summary
    assert [x.data for x in RecordingScan(tmp_path / "o.mcap").messages([TOPIC])] == [m[0], m[1], m[3]]


def test_drop_policy_drops_at_once(tmp_path):
    writer, gate = _stalled_writer(tmp_path / "d.mcap", max_queue_bytes=10_000, overload="drop",
                                   block_timeout_s=30.0)
    assert writer.submit(TOPIC, b"a" * 4000, 1) and writer.submit(TOPIC, b"b" * 4000, 2)
    t0 = time.monotonic()
    assert not writer.submit(TOPIC, b"c" * 4000, 3)
    assert time.monotonic() - t0 < 30.0  # not the block timeout
    gate.set()
    writer.close()
    assert writer.counts[TOPIC].dropped == 1 and writer.counts[TOPIC].messages == 2
