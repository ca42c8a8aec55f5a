"""Fuzzed decoders: random and mutated payloads give a message that keeps the protocol's invariants, or a
``ProtocolError`` (docs/protocol.md, "Validation").

The decoders are called as the services call them: a command with the rig's K, a frame with K and the
image shape. An accepted message must then satisfy what the decoder promises (not merely "no other
exception"): for instance a truncated command never decodes as a valid command with fewer channels.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (
    CommandKind,
    ProtocolError,
    decode_command,
    decode_control_reply,
    decode_control_request,
    decode_frame,
    decode_rig_description,
    decode_status,
    encode_command,
    encode_control_reply,
    encode_control_request,
    encode_frame,
    encode_rig_description,
    encode_status,
)
from protocol.messages import (
    CONTROL_ACTIONS,
    KNOWN_COMMAND_FLAGS,
    KNOWN_FRAME_FLAGS,
    PROTOCOL_VERSION,
    Command,
    ControlReply,
    ControlRequest,
    Frame,
    Status,
)
from tests.helpers import make_description

FUZZ_EXAMPLES = int(os.environ.get("POWERBEAM_FUZZ_EXAMPLES", "300"))
K = 5
SHAPE = (3, 4)


def _command(c: Command) -> None:
    assert c.version == PROTOCOL_VERSION and c.seq >= 1
    assert c.control.shape == (K,) and c.control.dtype == np.float64 and np.isfinite(c.control).all()
    assert isinstance(c.kind, CommandKind) and c.flags & ~KNOWN_COMMAND_FLAGS == 0


def _frame(f: Frame) -> None:
    assert f.version == PROTOCOL_VERSION and f.seq >= 1
    assert f.image.shape == SHAPE and f.image.dtype == np.float32
    assert f.control.shape == (K,) and np.isfinite(f.control).all() and math.isfinite(f.metric)
    assert f.flags & ~KNOWN_FRAME_FLAGS == 0


def _description(d) -> None:
    assert d.version == PROTOCOL_VERSION and d.num_channels >= 1
    assert all(math.isfinite(c.min) and math.isfinite(c.max) and c.min <= c.safe <= c.max for c in d.channels)
    assert d.image.width > 0 and d.image.height > 0
    assert len(d.geometry.subaperture_x_m) == len(d.geometry.subaperture_y_m)
    # Canonical: the decoded message re-encodes to bytes that decode to the same bytes again.
    once = encode_rig_description(d)
    assert encode_rig_description(decode_rig_description(once)) == once


def _status(s: Status) -> None:
    assert s.version == PROTOCOL_VERSION and s.node
    once = encode_status(s)
    assert encode_status(decode_status(once)) == once


def _request(r: ControlRequest) -> None:
    assert r.version == PROTOCOL_VERSION and r.action in CONTROL_ACTIONS
    assert r.path or r.action not in ("save", "load")


def _reply(r: ControlReply) -> None:
    assert r.version == PROTOCOL_VERSION
    once = encode_control_reply(r)
    assert encode_control_reply(decode_control_reply(once)) == once


# kind -> (decoder as a service calls it, a valid payload, the invariant of an accepted message)
CASES = {
    "command": (lambda b: decode_command(b, channels=K),
                encode_command(Command(seq=3, frame_seq=2, control=np.arange(float(K)))), _command),
    "frame": (lambda b: decode_frame(b, channels=K, image_shape=SHAPE),
              encode_frame(Frame(seq=1, command_seq=1, sim_time_s=0.5, metric=0.4,
                                 image=np.ones(SHAPE, np.float32), control=np.zeros(K), pixel_pitch_m=1e-3)),
              _frame),
    "rig_description": (decode_rig_description, encode_rig_description(make_description()), _description),
    "status": (decode_status,
               encode_status(Status(node="n", role="plant", state="running", counters={"a": 1}, gauges={"g": 0.5})),
               _status),
    "control_request": (decode_control_request,
                        encode_control_request(ControlRequest(action="save", path="/tmp/w.pt")), _request),
    "control_reply": (decode_control_reply,
                      encode_control_reply(ControlReply(ok=True, message="saved", controller="ai", phase="train",
                                                        training=True, values={"exchanges": 3.0})), _reply),
}


def _check(kind: str, data: bytes) -> None:
    decode, _, invariant = CASES[kind]
    try:
        message = decode(data)
    except ProtocolError:
        return  # the only exception a decoder may raise
    invariant(message)


def test_valid_payloads_meet_their_invariants() -> None:
    """The fuzzers' seeds themselves decode and pass: an invariant that rejects a valid message is wrong."""
    for decode, valid, invariant in CASES.values():
        invariant(decode(valid))


@pytest.mark.parametrize("kind", sorted(CASES))
@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=512))
def test_fuzz_random_bytes(kind: str, data: bytes) -> None:
    _check(kind, data)


@pytest.mark.parametrize("kind", sorted(CASES))
@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(st.tuples(st.sampled_from(["flip", "cut", "insert", "delete"]), st.integers(0, 10_000),
                              st.integers(0, 255)), min_size=1, max_size=6))
def test_fuzz_mutated_payloads(kind: str, ops) -> None:
    data = bytearray(CASES[kind][1])
    for op, pos, value in ops:
        if not data:
            break
        i = pos % len(data)
        if op == "flip":
            data[i] ^= value or 1
        elif op == "cut":
            del data[i:]
        elif op == "insert":
            data.insert(i, value)
        else:
            del data[i]
    _check(kind, bytes(data))


@pytest.mark.slow
def test_fuzz_ten_thousand_examples() -> None:
    """The slow suite's fuzz volume: 10,000 examples per message type and strategy."""
    env = dict(os.environ, POWERBEAM_FUZZ_EXAMPLES="10000")
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k",
                          "fuzz_r or fuzz_m"], env=env, capture_output=True, text=True, timeout=3600)
    assert out.returncode == 0, out.stdout[-3000:]
