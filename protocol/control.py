"""Asking a controller to do something at run time (docs/protocol.md, "Control")."""

from __future__ import annotations

from protocol import keys
from protocol.codec import decode_control_reply, encode_control_request
from protocol.messages import ControlReply, ControlRequest
from protocol.node import NodeError
from protocol.session import CONTROL_REQUEST_ENCODING, TransportConfig


def ask(rig: str, node: str, transport: TransportConfig, action: str, *, training: bool = False, path: str = "",
        timeout_s: float = 5.0) -> ControlReply:
    """Send one ControlRequest to ``powerbeam/<rig>/control/<node>`` and return the reply."""
    request = encode_control_request(ControlRequest(action=action, training=training, path=path))
    session = transport.open()
    try:
        for reply in session.get(keys.control(rig, node), payload=request, encoding=CONTROL_REQUEST_ENCODING,
                                 timeout=timeout_s):
            if reply.ok is not None:
                return decode_control_reply(reply.ok.payload.to_bytes())
        raise NodeError(f"no controller {node!r} of rig {rig!r} answered within {timeout_s:g} s")
    finally:
        session.close()
