"""``powerbeam recover``: rewrite a truncated recording into a valid, indexed MCAP file."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import Writer

from recorder.reading import RecordingError, RecordingScan, check_output_path


def recover(source: str | Path, target: str | Path) -> dict:
    """Copy every readable record of ``source`` into a finished file ``target``; report what was lost."""
    scan = RecordingScan(source)
    out = check_output_path(target, source)
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    per_topic: Counter[str] = Counter()
    topics: dict[int, str] = {}
    metadata = 0
    tmp = out.with_name(out.name + ".partial")
    with open(tmp, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="powerbeam recover")
        for record in scan.records():
            if isinstance(record, Schema):
                schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channel_map[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_map.get(record.schema_id, 0), record.metadata
                )
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channel_map:
                writer.add_message(channel_map[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                per_topic[topics[record.channel_id]] += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                metadata += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                      record.data)
        writer.finish()
    if not per_topic and not metadata:
        tmp.unlink()
        raise RecordingError(f"{source}: nothing readable to recover ({scan.stop_reason or 'empty'})")
    tmp.replace(out)
    return {
        "source": str(source),
        "output": str(out),
        "source_complete": scan.complete,
        "messages": sum(per_topic.values()),
        "channels": dict(per_topic),
        "metadata_records": metadata,
        "stopped_at_byte": scan.good_bytes,
        "source_bytes": scan.size,
        "lost_bytes": scan.lost_bytes,
        "stop_reason": scan.stop_reason,
    }
