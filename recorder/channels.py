"""How each Zenoh key of a rig becomes an MCAP channel, with its schema embedded.

Protocol messages keep their protobuf bytes unchanged (schema: the FileDescriptorSet
of ``powerbeam.proto``), so any MCAP reader with a protobuf decoder reads them.
Liveliness changes become JSON messages; PVA previews are ``foxglove.RawImage``.

Recording layout: one channel per key (``powerbeam/<rig>/frame``, ``command``,
``status/<node>``, ``info``) with the protobuf bytes as sent and the FileDescriptorSet of
``powerbeam.proto`` as schema; ``powerbeam/<rig>/alive`` (JSON, jsonschema) for liveliness
changes; ``powerbeam/<rig>/preview/pva`` (``foxglove.RawImage``, ``32FC1``, normalised to each
frame's peak). log_time = receive time, publish_time = the sender's ``publish_time_ns``,
sequence = the sender's ``seq`` (MCAP's field is 32 bit: the low 32 bits). Metadata records:
``software`` (versions), ``run_config`` (``powerbeam run``: the whole powerbeam.config.RunConfig),
``recorder``, ``rig_description``, ``recorder_summary`` (message counts and drops). A restarted
recorder writes ``run.1.mcap``, ... rather than overwriting.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from google.protobuf.message import DecodeError
from mcap_protobuf.schema import build_file_descriptor_set

from protocol import powerbeam_pb2 as pb
from protocol.codec import FrameDecoder
from protocol.wire import encode_varint

PROTOBUF = "protobuf"


@dataclass(frozen=True)
class ChannelKind:
    """Message type recorded on a channel: schema name/encoding/data and the message encoding."""

    name: str
    message_encoding: str
    schema_encoding: str
    schema_data: bytes
    proto: type | None = None


def _protobuf(message_class: type) -> ChannelKind:
    return ChannelKind(
        message_class.DESCRIPTOR.full_name,
        PROTOBUF,
        PROTOBUF,
        build_file_descriptor_set(message_class).SerializeToString(),
        message_class,
    )


FRAME = _protobuf(pb.Frame)
COMMAND = _protobuf(pb.Command)
STATUS = _protobuf(pb.Status)
RIG_DESCRIPTION = _protobuf(pb.RigDescription)
LIVELINESS = ChannelKind(
    "powerbeam.Liveliness",
    "json",
    "jsonschema",
    json.dumps(
        {
            "title": "powerbeam.Liveliness",
            "description": "A node's liveliness token appeared (alive=true) or disappeared (alive=false)",
            "type": "object",
            "properties": {"node": {"type": "string"}, "key": {"type": "string"}, "alive": {"type": "boolean"}},
            "required": ["node", "key", "alive"],
        }
    ).encode(),
)
UNKNOWN = ChannelKind("", "application/octet-stream", "", b"")


def _raw_image_kind() -> ChannelKind:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    return _protobuf(RawImage)


RAW_IMAGE = _raw_image_kind()

PREVIEW = "preview/pva"
"""The key leaf of the PVA previews, next to ``frame``: ``powerbeam/<rig>/preview/pva``."""


def preview_topic(frame_topic: str) -> str:
    """The preview channel beside a frame channel (``powerbeam/<rig>/frame`` -> ``powerbeam/<rig>/preview/pva``)."""
    return frame_topic.rsplit("/", 1)[0] + "/" + PREVIEW


class PreviewEncoder:
    """PVA images as serialized ``foxglove.RawImage``: ``32FC1`` normalised to the frame's peak, because
    Foxglove shows 32FC1 as 0..1 (an all-zero frame stays zero).

    The pixels are normalised into a buffer made once per shape, and the message is written as its small
    header (protobuf) followed by the ``data`` field, so a preview copies the pixels twice (into the buffer,
    into the message) instead of protobuf's five or six times: the live view makes one per image period
    beside a running loop (docs/benchmarks.md, "The live view"). One per writer; not shared between threads.
    """

    def __init__(self) -> None:
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        self._raw_image = RawImage
        self._data_tag = bytes([(RawImage.DESCRIPTOR.fields_by_name["data"].number << 3) | 2])  # length-delimited
        self.decode = FrameDecoder()
        """The frames' decoder (their pixels viewed in the payload, not copied)."""
        self._shown = np.empty(0, dtype="<f4")

    def image(self, pixels: np.ndarray, timestamp_ns: int) -> bytes:
        """The preview of a 2-D float32 image stamped ``timestamp_ns``."""
        height, width = pixels.shape
        if self._shown.shape != pixels.shape:
            self._shown = np.empty(pixels.shape, dtype="<f4")
        peak = float(pixels.max()) if pixels.size else 0.0
        if peak > 0:
            np.divide(pixels, peak, out=self._shown)
        else:
            self._shown[...] = pixels
        head = self._raw_image(width=width, height=height, encoding="32FC1", step=width * 4, frame_id="pva")
        head.timestamp.FromNanoseconds(timestamp_ns)
        # A field may come in any order on the wire: the data field after the others parses as the same message.
        return b"".join((head.SerializeToString(), self._data_tag, encode_varint(self._shown.nbytes),
                         memoryview(self._shown).cast("B")))


def kind_of(key: str) -> ChannelKind:
    """The channel kind of a key under ``powerbeam/<rig>/``."""
    parts = key.split("/")
    leaf = parts[2] if len(parts) > 2 else ""
    return {"frame": FRAME, "command": COMMAND, "status": STATUS, "info": RIG_DESCRIPTION}.get(leaf, UNKNOWN)


def header_of(kind: ChannelKind, data: bytes) -> tuple[int, int]:
    """(publish_time_ns, sequence) of a recorded payload; (0, 0) when it has none or does not parse."""
    if kind.proto is None or kind.proto not in (pb.Frame, pb.Command, pb.Status):
        return 0, 0
    msg = kind.proto()
    try:
        msg.ParseFromString(data)
    except (DecodeError, ValueError, RuntimeError):
        return 0, 0
    return max(int(msg.publish_time_ns), 0), int(msg.seq) & 0xFFFFFFFF
