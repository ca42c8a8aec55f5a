"""Codec: round trips, byte-exact framing, and typed rejection of malformed input."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import (
    ChannelCountMismatch,
    Command,
    CommandKind,
    Frame,
    ImageShapeMismatch,
    InvalidField,
    MalformedMessage,
    NonFiniteValue,
    ProtocolError,
    Status,
    VersionMismatch,
    decode_command,
    decode_frame,
    decode_frame_head,
    decode_rig_description,
    decode_status,
    encode_command,
    encode_frame,
    encode_frame_parts,
    encode_rig_description,
    encode_status,
)
from protocol import powerbeam_pb2 as pb
from tests.helpers import make_description

RNG = np.random.default_rng(1234)


def make_frame(h: int = 16, w: int = 12, k: int = 57) -> Frame:
    return Frame(
        seq=42, command_seq=41, sim_time_s=1.25e-3, metric=0.73, image=RNG.random((h, w), dtype=np.float32),
        control=RNG.standard_normal(k), pixel_pitch_m=7.8125e-4, publish_time_ns=1_700_000_000_123_456_789, flags=5,
    )


def make_command(k: int = 57) -> Command:
    return Command(seq=7, frame_seq=6, control=RNG.standard_normal(k), kind=CommandKind.MEASURE,
                   publish_time_ns=1_700_000_000_000_000_001)


def test_frame_round_trip() -> None:
    f = make_frame()
    g = decode_frame(encode_frame(f), channels=57, image_shape=(16, 12))
    for name in ("seq", "command_seq", "sim_time_s", "metric", "pixel_pitch_m", "publish_time_ns", "flags", "version"):
        assert getattr(g, name) == getattr(f, name), name
    assert g.image.dtype == np.float32 and g.image.shape == (16, 12)
    assert np.array_equal(g.image, f.image)
    assert np.array_equal(g.control, f.control)  # float64 through protobuf double: bit exact


def test_frame_encoding_is_canonical_protobuf() -> None:
    """The one-copy framing produces exactly the bytes protobuf itself would, for every shape and pixel pitch
    encoded one after another (the image field's header is made once per shape and pitch, then reused)."""
    for _ in range(2):
        for shape in [(1, 1), (3, 5), (256, 256), (17, 300), (5, 3)]:
            for pitch in (1.5e-3, 2.5e-4):
                f = dataclasses.replace(make_frame(*shape, k=3), pixel_pitch_m=pitch)
                ref = pb.Frame(
                    version=1, seq=f.seq, command_seq=f.command_seq, sim_time_s=f.sim_time_s,
                    publish_time_ns=f.publish_time_ns, metric=f.metric, flags=f.flags, control=list(f.control),
                    image=pb.Image(width=shape[1], height=shape[0], pixel_pitch_m=pitch, encoding="32FC1",
                                   data=f.image.tobytes()),
                ).SerializeToString()
                assert encode_frame(f) == ref, (shape, pitch)


def test_frame_head_is_the_payload_without_its_image() -> None:
    """The head is the payload's bytes before the image field and, read by protobuf, the payload's message
    with the image cleared; decoded, it gives every field of the frame but the pixels."""
    for shape in [(16, 12), (256, 256), (1, 1)]:
        f = make_frame(*shape, k=5)
        payload, head = encode_frame_parts(f)
        assert payload == encode_frame(f) and payload.startswith(head)
        whole, alone = pb.Frame(), pb.Frame()
        whole.ParseFromString(payload)
        alone.ParseFromString(head)
        whole.ClearField("image")
        assert alone == whole and not alone.HasField("image")
        g = decode_frame_head(head, channels=5)
        for name in ("seq", "command_seq", "sim_time_s", "metric", "publish_time_ns", "flags", "version"):
            assert getattr(g, name) == getattr(f, name), name
        assert np.array_equal(g.control, f.control) and g.image is None and g.pixel_pitch_m == 0.0


@pytest.mark.parametrize(
    "mutate, error, text",
    [
        (lambda m: setattr(m, "version", 3), VersionMismatch, "version 3"),
        (lambda m: setattr(m, "version", 0), VersionMismatch, "no protocol version"),
        (lambda m: setattr(m, "seq", 0), InvalidField, "seq"),
        (lambda m: setattr(m, "metric", float("inf")), NonFiniteValue, "metric"),
        (lambda m: m.control.pop(), ChannelCountMismatch, "4 values"),
        (lambda m: m.control.__setitem__(2, float("nan")), NonFiniteValue, "control"),
        (lambda m: setattr(m, "flags", 1 << 20), InvalidField, "flag"),
        (lambda m: m.image.CopyFrom(pb.Image(width=1, height=1, data=bytes(4))), InvalidField, "image field"),
    ],
)
def test_bad_frame_head_rejected(mutate, error, text) -> None:
    msg = pb.Frame()
    msg.ParseFromString(encode_frame_parts(make_frame(k=5))[1])
    mutate(msg)
    with pytest.raises(error, match=text):
        decode_frame_head(msg.SerializeToString(), channels=5)


def test_frame_head_garbage_is_malformed() -> None:
    with pytest.raises(MalformedMessage, match="Frame head"):
        decode_frame_head(b"\xff" * 10)
    head = encode_frame_parts(make_frame(k=5))[1]
    for n in range(1, len(head)):  # every truncation fails or loses fields the checks then refuse
        try:
            g = decode_frame_head(head[:n], channels=5)
        except ProtocolError:
            continue
        raise AssertionError(f"a {n}-byte prefix of a {len(head)}-byte head decoded: {g}")


def test_command_round_trip() -> None:
    c = make_command()
    d = decode_command(encode_command(c), channels=57)
    assert (d.seq, d.frame_seq, d.kind, d.publish_time_ns, d.flags) == (7, 6, CommandKind.MEASURE, c.publish_time_ns, 0)
    assert np.array_equal(d.control, c.control)


def test_rig_description_round_trip() -> None:
    desc = make_description()
    assert decode_rig_description(encode_rig_description(desc)) == desc


def test_status_round_trip() -> None:
    s = Status(node="plant", role="plant", state="running", publish_time_ns=5, counters={"frames": 3},
               gauges={"rate": 1.5}, errors=("x",), seq=2)
    assert decode_status(encode_status(s)) == s


@pytest.mark.parametrize(
    "mutate, error, text",
    [
        (lambda m: setattr(m, "version", 2), VersionMismatch, "version 2"),
        (lambda m: setattr(m, "version", 0), VersionMismatch, "no protocol version"),
        (lambda m: m.control.append(1.0), ChannelCountMismatch, "58 values"),
        (lambda m: m.control.__setitem__(3, float("nan")), NonFiniteValue, r"control\[3\] = nan"),
        (lambda m: m.control.__setitem__(0, float("inf")), NonFiniteValue, "not finite"),
        (lambda m: m.control.__setitem__(56, float("-inf")), NonFiniteValue, r"control\[56\] = -inf"),
        (lambda m: (m.control.__setitem__(0, 1e308), m.control.__setitem__(9, float("nan"))), NonFiniteValue,
         r"control\[9\] = nan"),
        (lambda m: setattr(m, "kind", 7), InvalidField, "unknown kind"),
        (lambda m: setattr(m, "flags", 1), InvalidField, "reserved flag"),
        (lambda m: setattr(m, "seq", 0), InvalidField, "seq"),
    ],
)
def test_bad_command_rejected(mutate, error, text) -> None:
    msg = pb.Command()
    msg.ParseFromString(encode_command(make_command()))
    mutate(msg)
    with pytest.raises(error, match=text) as info:
        decode_command(msg.SerializeToString(), channels=57)
    assert isinstance(info.value, ProtocolError)
    assert info.value.message_type == "Command"


def test_finite_controls_whose_sum_overflows_are_accepted() -> None:
    """Huge finite controls are finite: a check that summed them first (their sum overflows to inf) would
    reject them, in commands and frames alike."""
    c = dataclasses.replace(make_command(), control=np.array([1.7e308] * 3 + [-1.7e308] * 54))
    assert np.array_equal(decode_command(encode_command(c), channels=57).control, c.control)
    f = dataclasses.replace(make_frame(), control=np.full(57, 1.7e308))
    assert np.array_equal(decode_frame(encode_frame(f), channels=57, image_shape=(16, 12)).control, f.control)


@pytest.mark.parametrize(
    "mutate, error, text",
    [
        (lambda m: setattr(m, "version", 3), VersionMismatch, "version 3"),
        (lambda m: m.ClearField("image"), ImageShapeMismatch, "no image"),
        (lambda m: setattr(m.image, "width", 13), ImageShapeMismatch, "16x13"),
        (lambda m: setattr(m.image, "data", m.image.data[:-4]), ImageShapeMismatch, "bytes"),
        (lambda m: setattr(m.image, "encoding", "mono8"), ImageShapeMismatch, "encoding"),
        (lambda m: setattr(m, "metric", float("nan")), NonFiniteValue, "metric"),
        (lambda m: m.control.pop(), ChannelCountMismatch, "56 values"),
        (lambda m: setattr(m, "flags", 1 << 20), InvalidField, "flag"),
    ],
)
def test_bad_frame_rejected(mutate, error, text) -> None:
    msg = pb.Frame()
    msg.ParseFromString(encode_frame(make_frame()))
    mutate(msg)
    with pytest.raises(error, match=text):
        decode_frame(msg.SerializeToString(), channels=57, image_shape=(16, 12))


def test_wrong_image_size_for_rig() -> None:
    with pytest.raises(ImageShapeMismatch, match="the rig publishes 256x256"):
        decode_frame(encode_frame(make_frame()), image_shape=(256, 256))


@pytest.mark.parametrize("which", ["command", "frame"])
def test_every_truncation_is_rejected(which: str) -> None:
    """Any prefix of a valid message is a ProtocolError, never a valid-looking message."""
    if which == "command":
        data = encode_command(make_command(k=5))
        decode = lambda b: decode_command(b, channels=5)  # noqa: E731
    else:
        data = encode_frame(make_frame(4, 3, k=5))
        decode = lambda b: decode_frame(b, channels=5, image_shape=(4, 3))  # noqa: E731
    decode(data)
    for cut in range(len(data)):
        with pytest.raises(ProtocolError):
            decode(data[:cut])


@pytest.mark.parametrize("payload", [b"", b"\x00", b"\xff" * 10, b"hello world", bytes(range(256))])
def test_garbage_is_malformed_or_version_error(payload: bytes) -> None:
    for decode in (decode_command, decode_frame, decode_rig_description, decode_status):
        with pytest.raises(ProtocolError):
            decode(payload)


def test_non_bytes_payload() -> None:
    with pytest.raises(MalformedMessage, match="bytes"):
        decode_command("not bytes")  # type: ignore[arg-type]


def test_rig_description_validation() -> None:
    msg = pb.RigDescription()
    msg.ParseFromString(encode_rig_description(make_description()))
    msg.channels[2].min = 20.0
    with pytest.raises(InvalidField, match="piston_02"):
        decode_rig_description(msg.SerializeToString())
    msg.ClearField("channels")
    with pytest.raises(InvalidField, match="no channels"):
        decode_rig_description(msg.SerializeToString())


def test_generated_code_matches_schema(tmp_path: Path) -> None:
    """protocol/powerbeam_pb2.py is what protoc makes of protocol/powerbeam.proto."""
    pytest.importorskip("grpc_tools")
    root = Path(__file__).resolve().parents[1] / "protocol"
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{root}", f"--python_out={tmp_path}",
         str(root / "powerbeam.proto")],
        check=True,
    )
    assert (tmp_path / "powerbeam_pb2.py").read_text() == (root / "powerbeam_pb2.py").read_text()
