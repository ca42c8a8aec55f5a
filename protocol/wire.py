"""Where a v1 frame's pixels lie in its payload: a protobuf wire-format walk (docs/protocol.md, section 3).

A frame is a 256 KiB protobuf message of which all but a few hundred bytes are one length-delimited field,
``Frame.image.data``. Parsing it with protobuf copies those pixels into a new ``bytes`` object; the
receiver then views that copy. :class:`FrameSplitter` instead walks the wire format (tags and lengths only,
never the pixels) and returns the message without its pixels, parsed by protobuf, and where the
pixels are, for ``np.frombuffer`` to view in the payload itself. The wire format is unchanged: any
protobuf encoder's frame is read the same way, and a generic decoder still reads every frame.

Only the plain layout is split: one ``image`` field holding one ``data`` field, which every protobuf
encoder writes. Anything else (a repeated field that protobuf would merge, a malformed tag or length)
returns ``None`` and the caller lets protobuf parse the whole payload, so its semantics and its errors
stay the reference.

The frames of one plant repeat their image field byte for byte up to the pixels (the same shape, pitch
and encoding every frame), and protobuf writes it last. So a receiver's splitter remembers that run of bytes from the
last frame it walked (:class:`Layout`), and the next frame is split without walking when its payload ends
with the same run and its pixels: if the bytes before it parse as a Frame (protobuf says they are whole
fields, so the run starts a field), the payload is that message with the remembered image field merged
into it, which is what protobuf makes of the whole payload (a field that comes again is merged, an image
before it included). If they do not parse, the walk decides, as before.
"""

from __future__ import annotations

from typing import NamedTuple

from google.protobuf.message import DecodeError, Message

from protocol import powerbeam_pb2 as pb

_LEN = 2  # wire type of length-delimited fields (bytes, strings, embedded messages)
_FIXED = {1: 8, 5: 4}  # wire types of fixed-size fields: their sizes in bytes
_IMAGE = 15  # Frame.image
_DATA = 15  # Image.data
IMAGE_TAG = bytes([(_IMAGE << 3) | _LEN])
"""The tag byte of ``Frame.image`` and of ``Image.data`` (both field 15, length-delimited)."""
SPLIT_MIN_BYTES = 64 * 1024
"""Smaller frames are parsed whole: below about 64-128 KiB the walk costs more than the copy it saves
(measured, docs/benchmarks.md)."""


class FrameParts(NamedTuple):
    """A frame payload split around its pixels."""

    message: Message
    """The Frame message without its pixels, parsed by protobuf (a ``pb.Frame`` whose ``image`` lacks its
    ``data`` field; version not checked)."""
    offset: int
    """Where the pixels start in the payload."""
    nbytes: int
    """How many bytes of pixels."""


class Layout(NamedTuple):
    """A plain frame's image field up to its pixels, learned from the last frame whose split was walked."""

    between: bytes
    """The payload's bytes from the image field's tag to the first pixel."""
    nbytes: int
    """How many bytes of pixels follow them, to the payload's end."""
    image_field: bytes
    """The head's image field: its tag, length and the Image's fields other than ``data``."""




def _varint(data: bytes, pos: int) -> tuple[int, int]:
    """The varint at ``pos`` and the position after it (IndexError past the end)."""
    value, shift = 0, 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint longer than 10 bytes")


def encode_varint(value: int) -> bytes:
    """``value`` (>= 0) as a protobuf varint."""
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _only_field(data: bytes, start: int, end: int, number: int) -> tuple[int, int, int] | None:
    """(tag start, value start, value end) of the one length-delimited field ``number`` in
    ``data[start:end]``, a well-formed run of fields; None if it is absent, repeated or malformed."""
    found = None
    pos = start
    while pos < end:
        tag_start = pos
        tag = data[pos]  # field numbers below 16 (all of v1's) make one-byte tags
        pos += 1
        if tag >= 0x80:
            tag, pos = _varint(data, tag_start)
        wire_type = tag & 7
        if wire_type == _LEN:
            size = data[pos]
            pos += 1
            if size >= 0x80:
                size, pos = _varint(data, pos - 1)
            value_start, pos = pos, pos + size
            if tag >> 3 == number:
                if found is not None:
                    return None
                found = (tag_start, value_start, pos)
        elif wire_type == 0:
            while data[pos] >= 0x80:
                pos += 1
            pos += 1
        elif wire_type in _FIXED:
            pos += _FIXED[wire_type]
        else:  # groups (3, 4) and the undefined 6, 7: protobuf's parser says what is wrong
            return None
    return found if pos == end else None


class FrameSplitter:
    """Splits frame payloads around their pixels, remembering the :class:`Layout` of the last frame it walked.

    One per receiver (a controller service, a recording's reader): the layout it remembers is that of the
    frames it reads, and no state is shared between receivers. The layout is one object, replaced whole, so a
    splitter may be used from several threads.
    """

    def __init__(self) -> None:
        self.layout: Layout | None = None

    def split(self, data: bytes) -> FrameParts | None:
        """The parts of a frame payload in the plain layout, or None (let protobuf parse it whole, and say
        what is wrong): always None for payloads under :data:`SPLIT_MIN_BYTES`, and for a head protobuf cannot
        parse."""
        parts, layout = _split(data, self.layout)
        if layout is not None:
            self.layout = layout
        return parts


def split_frame(data: bytes) -> FrameParts | None:
    """:meth:`FrameSplitter.split` with nothing remembered (each payload walked)."""
    return _split(data, None)[0]


def _split(data: bytes, layout: Layout | None) -> tuple[FrameParts | None, Layout | None]:
    """The parts of ``data`` (tried first as ``layout``, then walked) and the layout learned by a walk."""
    if len(data) < SPLIT_MIN_BYTES:
        return None, None
    if layout is not None:
        parts = _split_as(data, layout)
        if parts is not None:
            return parts, None
    try:
        image = _only_field(data, 0, len(data), _IMAGE)
        if image is None:
            return None, None
        image_tag, image_start, image_end = image
        pixels = _only_field(data, image_start, image_end, _DATA)
    except (IndexError, ValueError):
        return None, None
    if pixels is None:
        return None, None
    data_tag, offset, end = pixels
    image_head = data[image_start:data_tag] + data[end:image_end]
    image_field = IMAGE_TAG + encode_varint(len(image_head)) + image_head
    learned = None
    if end == image_end == len(data):  # protobuf's own order: the image last, its pixels last in it
        learned = Layout(data[image_tag:offset], end - offset, image_field)
    message = _parsed(b"".join((data[:image_tag], image_field, data[image_end:])))
    return (None if message is None else FrameParts(message, offset, end - offset)), learned


def _parsed(head: bytes) -> Message | None:
    """``head`` parsed as a Frame, or None where protobuf refuses it."""
    message = pb.Frame()
    try:
        message.ParseFromString(head)
    except (DecodeError, ValueError, RuntimeError):
        return None
    return message


def _split_as(data: bytes, layout: Layout) -> FrameParts | None:
    """The parts of ``data`` if it ends with ``layout``'s image field and its pixels after whole fields
    (protobuf parses them); None to walk it."""
    offset = len(data) - layout.nbytes
    start = offset - len(layout.between)
    if start < 0 or not data.startswith(layout.between, start):
        return None
    message = _parsed(data[:start])
    if message is None:
        return None
    message.MergeFromString(layout.image_field)
    return FrameParts(message, offset, layout.nbytes)
