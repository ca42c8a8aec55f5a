"""A Foxglove WebSocket client (subprotocol ``foxglove.sdk.v1``): what ``powerbeam bench view`` and the tests
connect to the live view with, speaking the protocol a Foxglove app speaks.

Text messages are JSON operations (``serverInfo``, ``advertise``, ``status``, ...); a binary message with
opcode 1 is one logged message: the client's subscription id (uint32 LE), the log time (uint64 LE, ns) and
the payload as the channel encodes it.
"""

from __future__ import annotations

import base64
import contextlib
import json
import struct
import time
from dataclasses import dataclass

from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass(frozen=True)
class Logged:
    """One message the server sent on a subscribed channel."""

    topic: str
    log_time_ns: int
    data: bytes


class ViewClient:
    """Connects to a view bridge, learns its channels, subscribes by topic and collects what it sends.

    ``max_queue``: messages websockets buffers unread before it stops reading the socket (1 and never reading:
    a stalled client)."""

    def __init__(self, url: str, connect_timeout_s: float = 10.0, max_queue: int = 16) -> None:
        self.url = url
        self.channels: dict[str, dict] = {}
        """Advertised channels by topic: ``id``, ``encoding``, ``schemaName``, ``schemaEncoding``, ``schema``."""
        self.server_info: dict = {}
        """The server's ``serverInfo`` (name, capabilities, session id)."""
        self.status: list[dict] = []
        """The server's ``status`` operations (its answers to bad requests)."""
        self._topics_by_sub: dict[int, str] = {}
        self._next_sub = 0
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(self._connect(connect_timeout_s, max_queue))

    def _connect(self, timeout_s: float, max_queue: int) -> ClientConnection:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None, compression=None,
                               open_timeout=timeout_s, proxy=None, max_queue=max_queue)
            except (OSError, InvalidHandshake):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def schema(self, topic: str) -> bytes:
        """A channel's schema as bytes (protobuf: the FileDescriptorSet, sent base64-encoded)."""
        ch = self.channels[topic]
        return base64.b64decode(ch["schema"]) if ch["schemaEncoding"] == "protobuf" else ch["schema"].encode()

    def wait_for(self, topics: list[str], timeout_s: float = 10.0) -> None:
        """Read until every topic is advertised (TimeoutError naming the missing ones)."""
        deadline = time.monotonic() + timeout_s
        while not set(topics) <= set(self.channels):
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"not advertised within {timeout_s:g} s: {sorted(set(topics) - set(self.channels))}")
            self._handle(self.ws.recv(timeout=left))

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            self._next_sub += 1
            self._topics_by_sub[self._next_sub] = topic
            subs.append({"id": self._next_sub, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def unsubscribe(self, topics: list[str]) -> None:
        """End this client's subscriptions to ``topics`` (messages already in flight may still come)."""
        ids = [sub for sub, topic in self._topics_by_sub.items() if topic in topics]
        for sub in ids:
            del self._topics_by_sub[sub]
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}))

    def collect(self, duration_s: float, until=None) -> list[Logged]:
        """Messages on subscribed channels for ``duration_s`` (or until ``until(messages)`` holds, or the server
        closes the connection)."""
        out: list[Logged] = []
        deadline = time.monotonic() + duration_s
        try:
            while (left := deadline - time.monotonic()) > 0 and not (until and until(out)):
                try:
                    logged = self._handle(self.ws.recv(timeout=left))
                except TimeoutError:
                    break
                if logged is not None:
                    out.append(logged)
        except ConnectionClosed:
            pass
        return out

    def _handle(self, message: str | bytes) -> Logged | None:
        if isinstance(message, bytes):
            if message[0] != MESSAGE_DATA:
                return None
            _, sub_id, log_time = _HEADER.unpack_from(message)
            return Logged(self._topics_by_sub.get(sub_id, ""), log_time, message[_HEADER.size:])
        op = json.loads(message)
        if op.get("op") == "advertise":
            for ch in op["channels"]:
                self.channels[ch["topic"]] = ch
        elif op.get("op") == "unadvertise":
            gone = set(op["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif op.get("op") == "serverInfo":
            self.server_info = op
        elif op.get("op") == "status":
            self.status.append(op)
        return None

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> ViewClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
