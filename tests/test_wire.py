"""The frame decoder's zero-copy path (``protocol.wire``) against protobuf's own parse of the whole payload.

Large frames are split around their pixels and the image is a view of the payload; the reference is the
same decoder with the split switched off, i.e. protobuf parsing every byte. Both must agree on every
payload: the same frame, or the same error.
"""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import Frame, ProtocolError, codec, decode_frame, encode_frame, wire
from protocol import powerbeam_pb2 as pb
from protocol.wire import SPLIT_MIN_BYTES, encode_varint, split_frame

DECODER = codec.FrameDecoder()
"""The receiver of these tests: its splitter remembers the layout of the last frame it walked."""
K = 7
BIG = (128, 160)  # 80 KiB of pixels: split
SMALL = (16, 12)  # parsed whole


def make_frame(shape=BIG, seed: int = 3) -> Frame:
    rng = np.random.default_rng(seed)
    return Frame(seq=9, command_seq=8, sim_time_s=0.25, metric=0.61, image=rng.random(shape, dtype=np.float32),
                 control=rng.standard_normal(K), pixel_pitch_m=2.5e-4, publish_time_ns=1_700_000_000_000_000_007,
                 flags=4)


def _outcome(data: bytes, split: bool):
    """What decoding gives: the frame's fields and pixels, or the error's type and text."""
    try:
        if split:
            f = DECODER(data, channels=K, image_shape=BIG)
        else:
            with mock.patch.object(codec, "_split", lambda *_: None):
                f = decode_frame(data, channels=K, image_shape=BIG)
    except ProtocolError as exc:
        return type(exc).__name__, str(exc)
    return (f.seq, f.command_seq, f.sim_time_s, f.metric, f.pixel_pitch_m, f.publish_time_ns, f.flags, f.version,
            f.control.tobytes(), f.image.shape, f.image.tobytes())


def _same(data: bytes):
    split, whole = _outcome(data, True), _outcome(data, False)
    assert split == whole
    return split


def _field(number: int, wire_type: int, value: bytes) -> bytes:
    tag = encode_varint((number << 3) | wire_type)
    return tag + (encode_varint(len(value)) + value if wire_type == 2 else value)


def _pieces(frame: Frame) -> tuple[bytes, bytes]:
    """The serialized Frame without its image, and the image submessage's bytes."""
    msg = pb.Frame()
    msg.ParseFromString(encode_frame(frame))
    image = msg.image.SerializeToString()
    msg.ClearField("image")
    return msg.SerializeToString(), image


def test_a_large_frame_is_a_view_of_its_payload() -> None:
    frame = make_frame()
    data = encode_frame(frame)
    assert len(data) >= SPLIT_MIN_BYTES and split_frame(data) is not None
    f = decode_frame(data, channels=K, image_shape=BIG)
    start = np.frombuffer(data, np.uint8).__array_interface__["data"][0]
    pixels = f.image.__array_interface__["data"][0]
    assert start < pixels and pixels + f.image.nbytes == start + len(data)  # the last field's bytes, not a copy
    assert not f.image.flags.writeable
    np.testing.assert_array_equal(f.image, frame.image)
    assert (f.seq, f.command_seq, f.metric, f.flags, f.pixel_pitch_m) == (9, 8, 0.61, 4, 2.5e-4)
    np.testing.assert_array_equal(f.control, frame.control)
    assert _same(data)[-1] == frame.image.tobytes()


def test_a_small_frame_is_parsed_whole() -> None:
    assert split_frame(encode_frame(make_frame(SMALL))) is None


def test_layouts_other_encoders_may_write_read_as_protobuf_reads_them() -> None:
    frame = make_frame()
    head, image = _pieces(frame)
    other = _pieces(make_frame(seed=4))[1]
    unknown = _field(20, 0, b"\x05") + _field(21, 2, b"xyz") + _field(22, 1, bytes(8)) + _field(23, 5, bytes(4))
    layouts = {
        "canonical": head + _field(15, 2, image),
        "image first": _field(15, 2, image) + head,
        "unknown fields around": unknown + head + unknown + _field(15, 2, image) + unknown,
        "unknown fields in the image": head + _field(15, 2, unknown + image + unknown),
        "pixels before the image's other fields": head + _field(15, 2, image[-(frame.image.nbytes + 4):]
                                                             + image[:-(frame.image.nbytes + 4)]),
        # protobuf merges a repeated embedded message and keeps the last bytes field: not split
        "image field twice": head + _field(15, 2, image) + _field(15, 2, other),
        "pixels twice": head + _field(15, 2, image + _field(15, 2, bytes(frame.image.nbytes))),
        "image field as a varint": head + _field(15, 0, b"\x01") + _field(15, 2, image),
    }
    seqs = {name: _same(data) for name, data in layouts.items()}
    assert seqs["canonical"] == seqs["image first"] == seqs["unknown fields around"] \
        == seqs["unknown fields in the image"] == seqs["pixels before the image's other fields"]
    assert seqs["image field twice"][-1] == make_frame(seed=4).image.tobytes()
    assert seqs["pixels twice"][-1] == bytes(frame.image.nbytes)
    DECODER.splitter.layout = None  # the walk leaves both to protobuf (a remembered layout splits the first: below)
    assert split_frame(layouts["image field twice"]) is None and split_frame(layouts["pixels twice"]) is None


def test_every_cut_of_a_large_frame_is_rejected_alike() -> None:
    data = encode_frame(make_frame())
    header = len(data) - make_frame().image.nbytes
    cuts = list(range(header + 2)) + list(range(len(data) - 9, len(data))) + [len(data) // 2]
    for cut in cuts:
        outcome = _same(data[:cut])
        assert isinstance(outcome[0], str) and outcome[0].endswith(("Mismatch", "Message", "Field", "Value")), cut


def _learn(data: bytes) -> bytes:
    """Split ``data`` by walking, so that the split remembers its layout; returns ``data``."""
    DECODER.splitter.layout = None
    with mock.patch.object(wire, "_only_field", wraps=wire._only_field) as walk:
        parts = DECODER.splitter.split(data)
    assert parts is not None and walk.called  # walked
    return data


def test_the_next_frame_of_a_layout_is_split_without_walking() -> None:
    """A plant's frames repeat their image field: the second is split by the remembered layout, with no walk,
    into what protobuf reads."""
    _learn(encode_frame(make_frame()))
    data = encode_frame(Frame(**{**make_frame(seed=6).__dict__, "seq": 10_000_000, "metric": 0.25}))
    with mock.patch.object(wire, "_only_field", side_effect=AssertionError("walked")):
        parts = DECODER.splitter.split(data)
        assert parts is not None and parts.message.seq == 10_000_000
        assert _same(data)[0] == 10_000_000


def test_payloads_that_only_end_like_the_layout_read_as_protobuf_reads_them() -> None:
    """The remembered image field and pixels end each payload below, but what comes before them is not
    whole fields (a field swallows them), or the field comes twice; or the layout was learned from an image
    whose pixels are not its last field. Each must decode as protobuf decodes it."""
    frame = make_frame()
    head, image = _pieces(frame)
    tail = _field(15, 2, image)  # the image field, its pixels last
    data = _learn(head + tail)
    assert data == encode_frame(frame)
    layout = DECODER.splitter.layout
    swallowed = head + _field(20, 2, b"x" * 3 + layout.image_field)[:-len(layout.image_field)]
    cases = {
        # a field 20 whose length covers the remembered image field (not in the payload) and more
        "swallowed": head + encode_varint((20 << 3) | 2) + encode_varint(len(tail) + 2) + b"ab" + tail,
        "prefix that ends inside a field": swallowed + tail,
        "image field twice": head + _field(15, 2, _pieces(make_frame(seed=4))[1]) + tail,
    }
    for name, payload in cases.items():
        _learn(data)
        assert _same(payload), name
    assert isinstance(_same(cases["swallowed"])[0], str)  # no image: an error, as protobuf says
    # learned from an image whose pixels come before its other fields: a payload cut after the pixels is
    # an image field that runs past the end, which protobuf rejects
    pixels_first = head + _field(15, 2, image[-(frame.image.nbytes + 4):] + image[:-(frame.image.nbytes + 4)])
    _learn(pixels_first)
    cut = pixels_first[:len(pixels_first) - (len(image) - frame.image.nbytes - 4)]
    assert isinstance(_same(cut)[0], str)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(st.tuples(st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 600),
                              st.integers(0, 255)), min_size=1, max_size=4))
def test_mutated_headers_decode_as_protobuf_decodes_them(ops) -> None:
    """Bytes changed where the tags, lengths and small fields are (the first few hundred bytes), with the
    unchanged frame's layout remembered (the split tries it first)."""
    data = bytearray(_learn(encode_frame(make_frame())))
    for op, pos, value in ops:
        if op == "flip":
            data[pos] ^= value or 1
        elif op == "insert":
            data.insert(pos, value)
        else:
            del data[pos]
    _same(bytes(data))


@pytest.mark.parametrize("kind", [bytearray, memoryview])
def test_a_buffer_that_is_not_bytes_is_copied_first(kind) -> None:
    """The caller keeps its buffer: the frame must not change when the caller reuses it."""
    buffer = bytearray(encode_frame(make_frame()))
    f = decode_frame(kind(buffer), channels=K, image_shape=BIG)
    before = f.image.copy()
    buffer[-4:] = b"\xff\xff\xff\xff"
    np.testing.assert_array_equal(f.image, before)


def test_receivers_share_no_layout() -> None:
    """Each receiver's decoder remembers its own frames' layout; the module keeps none (no global state)."""
    first, second = codec.FrameDecoder(), codec.FrameDecoder()
    first(encode_frame(make_frame()), channels=K, image_shape=BIG)
    assert first.splitter.layout is not None and second.splitter.layout is None
    split_frame(encode_frame(make_frame(seed=5)))
    assert second.splitter.layout is None
    assert not [name for name, value in vars(wire).items() if isinstance(value, wire.Layout)]
