"""powerbeam protocol v1, the bottom layer (imports no other package of the project).

What it holds: the key expressions (``keys``), the messages (``messages``) and their protobuf codec
(``codec``, ``wire``: large frames read without copying their pixels) with typed errors (``errors``);
the Zenoh session, its QoS and how a loop waits for samples (``session``); the node runtime, status
and liveliness (``node``, ``status``); latency histograms (``latency``); settings parsing
(``settings``); atomic files (``files``); client functions (``control``, ``pingpong``, ``router``,
``security``); and the conformance suite (``conformance``).

The one schema source is ``protocol/powerbeam.proto``; ``powerbeam_pb2.py`` is
generated from it (``python -m grpc_tools.protoc -Iprotocol --python_out=protocol
protocol/powerbeam.proto``; a test checks it is up to date). The full
specification is docs/protocol.md.
"""

from protocol import keys
from protocol.codec import (
    FrameDecoder,
    decode_command,
    decode_control_reply,
    decode_control_request,
    decode_frame,
    decode_frame_head,
    decode_rig_description,
    decode_status,
    encode_command,
    encode_control_reply,
    encode_control_request,
    encode_frame,
    encode_frame_parts,
    encode_rig_description,
    encode_status,
)
from protocol.errors import (
    ChannelCountMismatch,
    ImageShapeMismatch,
    InvalidField,
    MalformedMessage,
    NonFiniteValue,
    ProtocolError,
    VersionMismatch,
)
from protocol.messages import (
    IMAGE_ENCODING,
    PROTOCOL_VERSION,
    ChannelSpec,
    Command,
    CommandKind,
    ControlReply,
    ControlRequest,
    Frame,
    FrameFlag,
    Geometry,
    ImageSpec,
    RigDescription,
    Status,
    TimingMode,
)

__all__ = [
    "keys",
    "FrameDecoder",
    "decode_command",
    "decode_control_reply",
    "decode_control_request",
    "encode_control_reply",
    "encode_control_request",
    "ControlReply",
    "ControlRequest",
    "decode_frame",
    "decode_frame_head",
    "decode_rig_description",
    "decode_status",
    "encode_command",
    "encode_frame",
    "encode_frame_parts",
    "encode_rig_description",
    "encode_status",
    "ChannelCountMismatch",
    "ImageShapeMismatch",
    "InvalidField",
    "MalformedMessage",
    "NonFiniteValue",
    "ProtocolError",
    "VersionMismatch",
    "IMAGE_ENCODING",
    "PROTOCOL_VERSION",
    "ChannelSpec",
    "Command",
    "CommandKind",
    "Frame",
    "FrameFlag",
    "Geometry",
    "ImageSpec",
    "RigDescription",
    "Status",
    "TimingMode",
]
