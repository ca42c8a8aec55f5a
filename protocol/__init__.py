"""powerbeam protocol v1: keys, messages, the protobuf codec, and Zenoh session settings.

The one schema source is ``protocol/powerbeam.proto``; ``powerbeam_pb2.py`` is
generated from it (``python -m grpc_tools.protoc -Iprotocol --python_out=protocol
protocol/powerbeam.proto``; a test checks it is up to date). The full
specification is docs/protocol.md.
"""

from protocol import keys
from protocol.codec import (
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
