"""Typed errors of the protocol layer, and the one base of every user-facing error.

:class:`UserError` is what the ``powerbeam`` command reports as one line and a non-zero exit
(bad input, configuration, files, a peer that is missing): every package's user errors derive
from it, so the CLI catches one type. Anything else is a bug and keeps its traceback.

Every decoder failure is a :class:`ProtocolError`; its subclasses say which rule
was broken and carry a short ``reason`` code that services use as a counter key
(e.g. ``rejected.non_finite``).
"""

from __future__ import annotations


class UserError(Exception):
    """An error caused by the user's input or environment; its message is the whole report."""


class ProtocolError(UserError, ValueError):
    """A message that cannot be accepted: malformed, wrong version, or invalid content."""

    reason = "invalid"

    def __init__(self, message_type: str, detail: str) -> None:
        self.message_type = message_type
        self.detail = detail
        super().__init__(f"{message_type}: {detail}")


class MalformedMessage(ProtocolError):
    """The bytes are not a message of this type (truncated, corrupt, or foreign)."""

    reason = "malformed"


class VersionMismatch(ProtocolError):
    """The message declares a protocol major version this build does not speak."""

    reason = "version"


class ChannelCountMismatch(ProtocolError):
    """The control vector does not have the rig's number of channels K."""

    reason = "channels"


class ImageShapeMismatch(ProtocolError):
    """The image is missing, or its shape, encoding or byte count is wrong."""

    reason = "image"


class NonFiniteValue(ProtocolError):
    """A control value or metric is NaN or infinite."""

    reason = "non_finite"


class InvalidField(ProtocolError):
    """A field holds a value outside its allowed set (unknown kind, reserved flags, ...)."""

    reason = "invalid"
