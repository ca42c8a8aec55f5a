"""Encoding and validating decoding of every protocol message (docs/protocol.md).

The wire format is protobuf (``protocol/powerbeam.proto``, package
``powerbeam.v1``), so generic tools decode it from the schema alone.
Decoders never return a half-valid message: any rule broken raises a
:class:`~protocol.errors.ProtocolError` subclass and nothing else.

Fresh protobuf objects are built per call on purpose: upb keeps every
assignment in the message's arena, so reusing one message for large
payloads grows memory and time without bound.
"""

from __future__ import annotations

import math

import numpy as np
from google.protobuf.message import DecodeError, Message

from protocol import powerbeam_pb2 as pb
from protocol.errors import (
    ChannelCountMismatch,
    ImageShapeMismatch,
    InvalidField,
    MalformedMessage,
    NonFiniteValue,
    VersionMismatch,
)
from protocol.messages import (
    CONTROL_ACTIONS,
    IMAGE_ENCODING,
    KNOWN_COMMAND_FLAGS,
    KNOWN_FRAME_FLAGS,
    PROTOCOL_VERSION,
    ChannelSpec,
    Command,
    CommandKind,
    ControlReply,
    ControlRequest,
    Frame,
    Geometry,
    ImageSpec,
    RigDescription,
    Status,
    TimingMode,
)
from protocol.wire import IMAGE_TAG, FrameSplitter, encode_varint, split_frame

_PIXEL = np.dtype("<f4")
_TIMING_TO_WIRE = {TimingMode.LOCKSTEP: pb.TIMING_MODE_LOCKSTEP, TimingMode.FREERUN: pb.TIMING_MODE_FREERUN}
_TIMING_FROM_WIRE = {v: k for k, v in _TIMING_TO_WIRE.items()}
_KINDS = {pb.COMMAND_KIND_APPLY: CommandKind.APPLY, pb.COMMAND_KIND_MEASURE: CommandKind.MEASURE}


def _parse(message: Message, data: bytes, name: str) -> Message:
    """``message`` parsed from ``data`` with its version checked."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessage(name, f"payload must be bytes, got {type(data).__name__}")
    size = len(data)
    try:
        message.ParseFromString(bytes(data) if not isinstance(data, bytes) else data)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise MalformedMessage(name, f"not a valid {name} message ({size} bytes): {exc}") from None
    return _versioned(message, name, size)


def _versioned(message: Message, name: str, size: int) -> Message:
    """``message`` if it speaks this build's protocol version, else :class:`VersionMismatch`."""
    if message.version != PROTOCOL_VERSION:
        if message.version == 0:
            raise VersionMismatch(
                name, f"no protocol version in payload ({size} bytes); expected {PROTOCOL_VERSION}"
            )
        raise VersionMismatch(name, f"protocol version {message.version}, this build speaks {PROTOCOL_VERSION}")
    return message


def _control_vector(values, name: str, expected: int | None) -> np.ndarray:
    # A list and math.isfinite: numpy's fromiter and isfinite().all() cost a few us per call whatever the
    # size, so for a tracking command (K = 2) this takes 3.0 us instead of 7.4; at the beam's K = 57, 11.5 vs 12.4.
    values = list(values)
    if expected is not None and len(values) != expected:
        raise ChannelCountMismatch(name, f"control has {len(values)} values, the rig has K = {expected}")
    if not all(map(math.isfinite, values)):
        bad = next(i for i, v in enumerate(values) if not math.isfinite(v))
        raise NonFiniteValue(name, f"control[{bad}] = {values[bad]} is not finite")
    return np.array(values, dtype=np.float64)


# --- Command -----------------------------------------------------------------


def encode_command(command: Command) -> bytes:
    """Serialize a :class:`Command` to protobuf bytes."""
    return pb.Command(
        version=command.version,
        seq=command.seq,
        frame_seq=command.frame_seq,
        publish_time_ns=command.publish_time_ns,
        kind=int(command.kind),
        flags=command.flags,
        control=np.asarray(command.control, dtype=np.float64).tolist(),
    ).SerializeToString()


def decode_command(data: bytes, *, channels: int | None = None) -> Command:
    """Parse and validate a command; ``channels`` is the rig's K when known.

    Raises :class:`ProtocolError` for malformed bytes, a wrong version, a wrong
    K, a NaN/Inf value, an unknown kind, reserved flags, or a zero sequence number.
    """
    msg = _parse(pb.Command(), data, "Command")
    if msg.seq == 0:
        raise InvalidField("Command", "seq must be >= 1")
    kind = _KINDS.get(msg.kind)
    if kind is None:
        raise InvalidField("Command", f"unknown kind {msg.kind}")
    if msg.flags & ~KNOWN_COMMAND_FLAGS:
        raise InvalidField("Command", f"reserved flag bits set: {msg.flags:#x}")
    control = _control_vector(msg.control, "Command", channels)
    return Command(
        seq=msg.seq,
        frame_seq=msg.frame_seq,
        control=control,
        kind=kind,
        publish_time_ns=msg.publish_time_ns,
        flags=msg.flags,
        version=msg.version,
    )


# --- Frame -------------------------------------------------------------------


def encode_frame(frame: Frame) -> bytes:
    """Serialize a :class:`Frame` (image as float32 little-endian, row-major).

    The output is byte-identical to ``pb.Frame(...).SerializeToString()`` (a test
    checks it), but the pixels are copied once instead of three times: protobuf
    serializes the small fields, and the length-delimited image field (number 15,
    emitted last as protobuf itself does) is framed around the raw pixel buffer.
    """
    return encode_frame_parts(frame)[0]


def encode_frame_parts(frame: Frame) -> tuple[bytes, bytes]:
    """A frame's payload (:func:`encode_frame`'s bytes) and its head: the payload's bytes before the image
    field, itself a ``Frame`` message with every field but ``image`` (docs/protocol.md, section 3.1). The
    plant service sends the head as the frame sample's attachment, so a receiver that needs no pixels reads
    it (:func:`decode_frame_head`) instead of copying the payload out of Zenoh."""
    image = np.ascontiguousarray(frame.image, dtype=_PIXEL)
    if image.ndim != 2:
        raise ValueError(f"frame image must be 2-D, got shape {image.shape}")
    head = pb.Frame(
        version=frame.version,
        seq=frame.seq,
        command_seq=frame.command_seq,
        sim_time_s=frame.sim_time_s,
        publish_time_ns=frame.publish_time_ns,
        metric=frame.metric,
        flags=frame.flags,
        control=np.asarray(frame.control, dtype=np.float64).tolist(),
    ).SerializeToString()
    payload = b"".join((head, _image_prefix(image.shape, frame.pixel_pitch_m), memoryview(image).cast("B")))
    return payload, head


_IMAGE_PREFIXES: dict[tuple[int, int, float], bytes] = {}


def _image_prefix(shape: tuple[int, int], pixel_pitch_m: float) -> bytes:
    """The bytes of a frame's image field before its pixels (tag, length, the Image header, the data field's
    tag and length): the same for every frame of a rig, so they are made once per shape and pitch."""
    key = (shape[0], shape[1], pixel_pitch_m)
    prefix = _IMAGE_PREFIXES.get(key)
    if prefix is None:
        image_head = pb.Image(
            width=shape[1], height=shape[0], pixel_pitch_m=pixel_pitch_m, encoding=IMAGE_ENCODING
        ).SerializeToString()
        nbytes = shape[0] * shape[1] * _PIXEL.itemsize
        data_field_head = IMAGE_TAG + encode_varint(nbytes)
        image_len = len(image_head) + len(data_field_head) + nbytes
        prefix = IMAGE_TAG + encode_varint(image_len) + image_head + data_field_head
        if pixel_pitch_m > 0 and len(_IMAGE_PREFIXES) < 64:  # a few rigs per process: bounded, never -0.0 or NaN
            _IMAGE_PREFIXES[key] = prefix
    return prefix


class FrameDecoder:
    """A receiver's frame decoder: :func:`decode_frame` with the layout of its frames remembered
    (:class:`protocol.wire.FrameSplitter`), so that each next frame of a plant is split without a walk."""

    def __init__(self) -> None:
        self.splitter = FrameSplitter()

    def __call__(self, data: bytes, *, channels: int | None = None,
                 image_shape: tuple[int, int] | None = None) -> Frame:
        return decode_frame(data, channels=channels, image_shape=image_shape, splitter=self.splitter)


def decode_frame(
    data: bytes, *, channels: int | None = None, image_shape: tuple[int, int] | None = None,
    splitter: FrameSplitter | None = None,
) -> Frame:
    """Parse and validate a frame; ``channels`` (K) and ``image_shape`` (height, width) when known.

    The returned image is a read-only float32 view. For frames of 64 KiB and more it views the pixels in
    ``data`` itself: protobuf parses the message around them (:mod:`protocol.wire`), so they are not copied;
    smaller frames are parsed whole and view protobuf's copy. ``splitter`` remembers a layout between calls
    (a receiver owns one: :class:`FrameDecoder`); without one each payload is walked.
    """
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)  # a view of a buffer its owner may still change is not a frame
    parts = _split(data, splitter) if isinstance(data, bytes) else None
    if parts is None:  # not the plain layout, or not a frame: protobuf parses it whole and says what is wrong
        msg = _parse(pb.Frame(), data, "Frame")
        img = msg.image if msg.HasField("image") else None
        buffer, offset = (b"" if img is None else img.data), 0
        nbytes = len(buffer)
    else:
        msg = _versioned(parts.message, "Frame", len(data))
        img = msg.image
        buffer, offset, nbytes = data, parts.offset, parts.nbytes
    if msg.seq == 0:
        raise InvalidField("Frame", "seq must be >= 1")
    if img is None:
        raise ImageShapeMismatch("Frame", "no image in frame (payload truncated?)")
    if img.encoding != IMAGE_ENCODING:
        raise ImageShapeMismatch("Frame", f"image encoding {img.encoding!r}, expected {IMAGE_ENCODING!r}")
    if image_shape is not None and (img.height, img.width) != tuple(image_shape):
        raise ImageShapeMismatch(
            "Frame", f"image is {img.height}x{img.width}, the rig publishes {image_shape[0]}x{image_shape[1]}"
        )
    if nbytes != img.width * img.height * _PIXEL.itemsize or img.width == 0 or img.height == 0:
        raise ImageShapeMismatch(
            "Frame", f"image {img.height}x{img.width} needs {img.width * img.height * 4} bytes, got {nbytes}"
        )
    control = _frame_control(msg, "Frame", channels)
    image = np.frombuffer(buffer, dtype=_PIXEL, count=nbytes // _PIXEL.itemsize, offset=offset)
    return _frame(msg, control, image.reshape(img.height, img.width), img.pixel_pitch_m)


def _split(data: bytes, splitter: FrameSplitter | None):
    return split_frame(data) if splitter is None else splitter.split(data)


def _frame(msg: Message, control: np.ndarray, image: np.ndarray | None, pixel_pitch_m: float) -> Frame:
    """The :class:`Frame` of a checked message (a whole frame's, or a head's with no image)."""
    return Frame(
        seq=msg.seq,
        command_seq=msg.command_seq,
        sim_time_s=msg.sim_time_s,
        metric=msg.metric,
        image=image,
        control=control,
        pixel_pitch_m=pixel_pitch_m,
        publish_time_ns=msg.publish_time_ns,
        flags=msg.flags,
        version=msg.version,
    )


def _frame_control(msg: Message, name: str, channels: int | None) -> np.ndarray:
    """The checks a frame and a frame's head share after their sequence number: a finite metric, known
    flags, K finite control values; the control vector."""
    if not math.isfinite(msg.metric):
        raise NonFiniteValue(name, f"metric {msg.metric!r} is not finite")
    if msg.flags & ~KNOWN_FRAME_FLAGS:
        raise InvalidField(name, f"unknown flag bits set: {msg.flags:#x}")
    return _control_vector(msg.control, name, channels)


def decode_frame_head(data: bytes, *, channels: int | None = None) -> Frame:
    """Parse and validate a frame's head (:func:`encode_frame_parts`; a frame sample's attachment): the
    frame without its pixels, for receivers that need none (``image`` None, ``pixel_pitch_m`` 0.0).

    The same checks as :func:`decode_frame` but the image's; a head that carries an image field is
    refused (:class:`InvalidField`): it is not a head.
    """
    msg = _parse(pb.Frame(), data, "Frame head")
    if msg.HasField("image"):
        raise InvalidField("Frame head",
                           f"the head of a frame has no image field (15); this one ({len(data)} bytes) has one")
    if msg.seq == 0:
        raise InvalidField("Frame head", "seq must be >= 1")
    return _frame(msg, _frame_control(msg, "Frame head", channels), None, 0.0)


# --- RigDescription ----------------------------------------------------------


def encode_rig_description(desc: RigDescription) -> bytes:
    """Serialize a :class:`RigDescription`."""
    g = desc.geometry
    return pb.RigDescription(
        version=desc.version,
        rig=desc.rig,
        scenario=desc.scenario,
        channels=[
            pb.ChannelSpec(name=c.name, unit=c.unit, min=c.min, max=c.max, safe=c.safe, max_slew=c.max_slew)
            for c in desc.channels
        ],
        image=pb.ImageSpec(
            width=desc.image.width,
            height=desc.image.height,
            pixel_pitch_m=desc.image.pixel_pitch_m,
            origin_x_m=desc.image.origin_x_m,
            origin_y_m=desc.image.origin_y_m,
            encoding=desc.image.encoding,
        ),
        time_step_s=desc.time_step_s,
        timing_mode=_TIMING_TO_WIRE[TimingMode(desc.timing_mode)],
        frame_period_s=desc.frame_period_s,
        geometry=pb.Geometry(
            subaperture_x_m=list(g.subaperture_x_m),
            subaperture_y_m=list(g.subaperture_y_m),
            subaperture_diameter_m=g.subaperture_diameter_m,
            beamlet_radius_m=g.beamlet_radius_m,
            wavelength_m=g.wavelength_m,
            distance_m=g.distance_m,
            controls_per_subaperture=g.controls_per_subaperture,
            aperture_diameter_m=g.aperture_diameter_m,
        ),
        metric=desc.metric,
        config_json=desc.config_json,
        software=desc.software,
        state=desc.state,
        seed=desc.seed,
    ).SerializeToString()


def decode_rig_description(data: bytes) -> RigDescription:
    """Parse and validate a rig description (at least one channel, a sane image, finite limits)."""
    msg = _parse(pb.RigDescription(), data, "RigDescription")
    if len(msg.channels) == 0:
        raise InvalidField("RigDescription", "no channels")
    channels = []
    for i, c in enumerate(msg.channels):
        if not (math.isfinite(c.min) and math.isfinite(c.max) and c.min <= c.max):
            raise InvalidField("RigDescription", f"channel {i} ({c.name!r}) has invalid limits [{c.min}, {c.max}]")
        if not (c.min <= c.safe <= c.max):
            raise InvalidField("RigDescription", f"channel {i} ({c.name!r}) safe value {c.safe} outside its limits")
        channels.append(ChannelSpec(c.name, c.unit, c.min, c.max, c.safe, c.max_slew))
    im = msg.image
    if im.width == 0 or im.height == 0:
        raise ImageShapeMismatch("RigDescription", f"image shape {im.height}x{im.width}")
    if im.encoding != IMAGE_ENCODING:
        raise ImageShapeMismatch("RigDescription", f"image encoding {im.encoding!r}, expected {IMAGE_ENCODING!r}")
    if msg.timing_mode not in _TIMING_FROM_WIRE:
        raise InvalidField("RigDescription", f"unknown timing mode {msg.timing_mode}")
    g = msg.geometry
    if len(g.subaperture_x_m) != len(g.subaperture_y_m):
        raise InvalidField("RigDescription", "subaperture x and y centre lists differ in length")
    return RigDescription(
        rig=msg.rig,
        scenario=msg.scenario,
        channels=tuple(channels),
        image=ImageSpec(im.width, im.height, im.pixel_pitch_m, im.origin_x_m, im.origin_y_m, im.encoding),
        time_step_s=msg.time_step_s,
        timing_mode=_TIMING_FROM_WIRE[msg.timing_mode],
        frame_period_s=msg.frame_period_s,
        geometry=Geometry(
            subaperture_x_m=tuple(g.subaperture_x_m),
            subaperture_y_m=tuple(g.subaperture_y_m),
            subaperture_diameter_m=g.subaperture_diameter_m,
            beamlet_radius_m=g.beamlet_radius_m,
            wavelength_m=g.wavelength_m,
            distance_m=g.distance_m,
            controls_per_subaperture=g.controls_per_subaperture,
            aperture_diameter_m=g.aperture_diameter_m,
        ),
        metric=msg.metric,
        config_json=msg.config_json,
        software=msg.software,
        state=msg.state,
        seed=msg.seed,
        version=msg.version,
    )


# --- Status ------------------------------------------------------------------


def encode_status(status: Status) -> bytes:
    """Serialize a :class:`Status`."""
    return pb.Status(
        version=status.version,
        node=status.node,
        role=status.role,
        publish_time_ns=status.publish_time_ns,
        state=status.state,
        counters={k: int(v) for k, v in status.counters.items()},
        gauges={k: float(v) for k, v in status.gauges.items()},
        errors=list(status.errors),
        seq=status.seq,
        phase=status.phase,
    ).SerializeToString()


def decode_status(data: bytes) -> Status:
    """Parse a status message."""
    msg = _parse(pb.Status(), data, "Status")
    if not msg.node:
        raise InvalidField("Status", "no node name")
    return Status(
        node=msg.node,
        role=msg.role,
        state=msg.state,
        publish_time_ns=msg.publish_time_ns,
        counters=dict(msg.counters),
        gauges=dict(msg.gauges),
        errors=tuple(msg.errors),
        seq=msg.seq,
        phase=msg.phase,
        version=msg.version,
    )


# --- Control -----------------------------------------------------------------------


def encode_control_request(request: ControlRequest) -> bytes:
    """Serialize a :class:`ControlRequest`."""
    return pb.ControlRequest(version=request.version, action=request.action, training=request.training,
                             path=request.path).SerializeToString()


def decode_control_request(data: bytes) -> ControlRequest:
    """Parse a control request; the action must be one of status, train, save, load (with a path)."""
    msg = _parse(pb.ControlRequest(), data, "ControlRequest")
    if msg.action not in CONTROL_ACTIONS:
        raise InvalidField("ControlRequest", f"unknown action {msg.action!r}; one of {', '.join(CONTROL_ACTIONS)}")
    if msg.action in ("save", "load") and not msg.path:
        raise InvalidField("ControlRequest", f"action {msg.action} needs a path")
    return ControlRequest(action=msg.action, training=msg.training, path=msg.path, version=msg.version)


def encode_control_reply(reply: ControlReply) -> bytes:
    """Serialize a :class:`ControlReply`."""
    return pb.ControlReply(version=reply.version, ok=reply.ok, message=reply.message, controller=reply.controller,
                           phase=reply.phase, training=reply.training,
                           values={k: float(v) for k, v in reply.values.items()}).SerializeToString()


def decode_control_reply(data: bytes) -> ControlReply:
    """Parse a control reply."""
    msg = _parse(pb.ControlReply(), data, "ControlReply")
    return ControlReply(ok=msg.ok, message=msg.message, controller=msg.controller, phase=msg.phase,
                        training=msg.training, values=dict(msg.values), version=msg.version)
