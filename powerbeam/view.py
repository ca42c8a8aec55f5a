"""``powerbeam view``: a rig's live traffic served to Foxglove over its WebSocket protocol (``foxglove-sdk``).

The bridge is a Zenoh node beside the loop, like the recorder, and nothing upstream ever waits for it: each key
it reads lands in a bounded Zenoh ``RingChannel`` (newest wins, so Zenoh's receive thread never waits for Python
and the queue never grows), one thread per key drains it, frames and commands are subscribed to only while a
client subscribes to their channels, and the foxglove-sdk server (its Rust core) keeps a bounded backlog per
client whose oldest messages it drops, so a slow or stalled client is skipped, never felt upstream. What a
watching client does cost is the CPU of receiving every frame (docs/benchmarks.md, "The live view").

Channels and schemas are the recorder's (recorder.channels), so ``docs/foxglove/powerbeam-layout.json``
works live unchanged:

- ``powerbeam/<rig>/frame`` (``powerbeam.v1.Frame``): the frames the bridge takes, their pixels removed (header,
  metric J, applied controls: what the plots need): by default the plant's latest frame once per image period
  (a query), with ``every_frame`` every frame at the loop's rate;
- ``powerbeam/<rig>/preview/pva`` (``foxglove.RawImage``, 32FC1 normalised to the frame's peak): the newest
  frame's image at most ``image_rate_hz`` times per second (by receive time), built only when due;
- ``powerbeam/<rig>/command`` (as sent: the newest per image period, every one with ``every_frame``),
  ``status/<node>`` (as sent) and ``alive`` (JSON liveliness).

Nothing is parsed or encoded for a channel no client subscribes to. Log times are the bridge's receive
times, as the recorder's are.
"""

from __future__ import annotations

import collections
import ipaddress
import json
import os
import resource
import threading
import time
from collections.abc import Callable

import foxglove
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from protocol import keys
from protocol import powerbeam_pb2 as pb
from protocol.errors import UserError
from protocol.files import write_json
from protocol.node import Node, NodeState
from protocol.session import TransportConfig
from recorder.channels import COMMAND, FRAME, LIVELINESS, RAW_IMAGE, STATUS, ChannelKind, PreviewEncoder, preview_topic

RINGS = {"frame": 4, "command": 64, "status": 64}
"""Samples each key's Zenoh ring keeps before the oldest is overwritten (frames: about 1 MiB of tracking frames)."""


POLL_TIMEOUT_S = 0.5
"""How long one latest-frame query waits for the plant's answer."""
FALLBACK_S = 2.0
"""Without an answer to the latest-frame query for this long, the view subscribes to every frame instead."""
STOP_WAIT_S = 2.0
"""How long the server's stop waits for the clients' close handshakes."""


class ViewError(UserError, ValueError):
    """The bridge cannot serve (a bad or busy address): one line for the user."""


class ViewConfig(BaseModel):
    """What ``powerbeam view`` serves and where (frozen; ``powerbeam view --config`` reads it as JSON)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rig: str = keys.DEFAULT_RIG
    """The rig whose keys are served."""
    node: str = "view"
    """Node name (liveliness and status keys)."""
    host: str = "127.0.0.1"
    """WebSocket address. Loopback by default: the Foxglove WebSocket has no authentication (docs/security.md)."""
    port: int = Field(8765, ge=0, le=65535)
    """WebSocket port (0: any free one, named in the ready line)."""
    image_rate_hz: float = Field(30.0, gt=0)
    """At most this many PVA images per second (newest frame wins); without ``every_frame`` also the rate at
    which frames (J, controls) are shown."""
    every_frame: bool = False
    """Subscribe to every frame (J and the controls at the loop's rate), which makes the view receive every
    frame in full and costs the loop CPU (docs/benchmarks.md, "The live view"); by default the view asks the
    plant for its latest frame once per image period instead (and subscribes only when nothing answers)."""
    backlog: int = Field(1024, ge=1)
    """Messages buffered per client before its oldest are dropped (foxglove-sdk's ``message_backlog_size``):
    what bounds the memory a stalled client holds. Frames without pixels are ~100 bytes, so at the loop's
    rate the backlog is mostly frames: 1024 messages at 1000 frames/s and 30 images/s hold ~30 tracking
    images (~8 MiB); at ``image_rate_hz`` near the frame rate, lower it (64 images = 16 MiB)."""
    nice: int = Field(19, ge=0, le=19)
    """The CPU niceness of ``powerbeam view``'s process, every thread of it (:func:`lower_priority`): at 19, the
    lowest priority, the loop's processes have the cores whenever they want them and the bridge runs in what
    they leave; 0: the loop's own priority. The live view is an observer: it should never win a core from the
    loop (docs/benchmarks.md, "The live view")."""
    summary_path: str | None = None
    """Write the bridge's summary here as JSON on exit."""
    status_period_s: float = Field(1.0, gt=0)
    """Seconds between status messages."""
    transport: TransportConfig = Field(default_factory=TransportConfig)
    """Zenoh endpoints and mode (Zenoh's access control applies to the bridge as to any client)."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) as (host, port); a :class:`ViewError` saying why not."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ViewError(f"view address {text!r} is not HOST:PORT (e.g. 127.0.0.1:8765)")
    return host, int(port)


def exposure_warning(host: str) -> str | None:
    """The warning for an address other than loopback: anyone who reaches it sees the rig's data."""
    try:
        if ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        if host == "localhost":
            return None
    return (f"warning: the live view listens on {host}, not loopback: the Foxglove WebSocket has no "
            "authentication, anyone who reaches that address sees the rig's frames, commands and status "
            "(docs/security.md)")


class _Subscriptions:
    """foxglove-sdk's server listener: counts the clients' channel subscriptions (a status gauge) and tells the
    bridge when the first one to a topic arrives and the last one goes."""

    def __init__(self, on_change: Callable[[str, int], None]) -> None:
        self.by_topic: collections.Counter[str] = collections.Counter()
        self.on_change = on_change

    @property
    def count(self) -> int:
        return sum(self.by_topic.values())

    def on_subscribe(self, client, channel) -> None:
        self.by_topic[channel.topic] += 1
        self.on_change(channel.topic, self.by_topic[channel.topic])

    def on_unsubscribe(self, client, channel) -> None:
        self.by_topic[channel.topic] -= 1
        self.on_change(channel.topic, self.by_topic[channel.topic])


class _Feed:
    """One key's Zenoh subscription into a bounded ring (newest wins), drained by its own thread into ``take``."""

    def __init__(self, bridge: ViewBridge, key: str, ring: int, take: Callable[[str, zenoh.Sample, int], None],
                 wake_key: str, min_period_s: float = 0.0) -> None:
        self.bridge, self.key, self.ring, self.take, self.wake_key = bridge, key, ring, take, wake_key
        self.min_period_s = min_period_s
        """At most one sample per this long (the ring keeps the newest meanwhile); 0: every sample."""
        self.stopping = threading.Event()
        self.subscriber = None
        self.thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.subscriber is not None

    def start(self, session: zenoh.Session) -> None:
        self.stopping.clear()
        self.subscriber = session.declare_subscriber(self.key, zenoh.handlers.RingChannel(self.ring))
        self.thread = threading.Thread(target=self._drain, name=f"view-{self.key.rsplit('/', 1)[-1]}", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        if self.subscriber is None:
            return
        # The thread blocked in recv() must return before the subscriber is undeclared (Zenoh refuses both at
        # once): the wake token reaches this session's own subscribers only.
        self.stopping.set()
        self.bridge.wake(self.wake_key)
        self.thread.join(timeout=5)
        self.subscriber.undeclare()
        self.subscriber = None

    def _drain(self) -> None:
        token, bridge = self.bridge.wake_token, self.bridge
        while not self.stopping.is_set():
            sample = self.subscriber.recv()
            payload = sample.payload
            if len(payload) == len(token) and payload.to_bytes() == token:
                continue
            try:
                self.take(str(sample.key_expr), sample, time.time_ns())
            except Exception as exc:  # one bad payload (a foreign publisher) must not end the view
                bridge.counts["bad_payloads"] += 1
                bridge.errors.append(f"{sample.key_expr}: {exc}")
            if self.min_period_s:
                self.stopping.wait(self.min_period_s)


class _Poller:
    """The plant's latest frame asked for once per image period (a query: protocol/keys.latest_frame) instead
    of every frame received: the loop pays for a few frames a second, not for all of them. While nothing
    answers for FALLBACK_S (a replay, a plant without the queryable), every frame is subscribed to instead, until
    an answer comes again."""

    def __init__(self, bridge: ViewBridge, period_s: float, fallback: _Feed) -> None:
        self.bridge, self.period_s, self.fallback = bridge, period_s, fallback
        self.stopping = threading.Event()
        self.thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.thread is not None

    def start(self, session: zenoh.Session) -> None:
        self.stopping.clear()
        self.thread = threading.Thread(target=self._poll, args=(session,), name="view-latest", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        if self.thread is None:
            return
        self.stopping.set()
        self.thread.join(timeout=5)
        self.fallback.stop()
        self.thread = None

    def _poll(self, session: zenoh.Session) -> None:
        bridge = self.bridge
        key, topic = keys.latest_frame(bridge.rig_name), keys.frame(bridge.rig_name)
        answered = time.monotonic()
        while not self.stopping.wait(self.period_s):
            got = False
            try:
                for reply in session.get(key, timeout=POLL_TIMEOUT_S):
                    if reply.ok is not None:
                        got = True
                        bridge.take_frame(topic, reply.ok, time.time_ns())
            except Exception as exc:  # a session closing under us, a bad reply: the next poll tries again
                bridge.errors.append(f"latest frame: {exc}")
            now = time.monotonic()
            if got:
                answered = now
                self.fallback.stop()
            elif now - answered > FALLBACK_S and not self.fallback.running:
                self.fallback.start(session)


def lower_priority(nice: int) -> None:
    """Every thread of this process at niceness ``nice`` at least (Linux keeps a niceness per thread; threads
    started later inherit their starter's): what ``powerbeam view`` does with :attr:`ViewConfig.nice` before
    the bridge starts and once it is ready. A bridge run inside another program leaves that program's priority
    alone. Raising one's niceness needs no privilege; where the OS refuses (another platform, a thread gone
    meanwhile) the process runs as it is."""
    if nice <= 0:
        return
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        threads = [0]
    for tid in threads:
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) < nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:
            pass


def _head_of(payload: bytes) -> bytes:
    """A frame sent without its head (docs/protocol.md 3.1) as its head: the frame without its pixels."""
    message = pb.Frame()
    message.ParseFromString(payload)
    message.ClearField("image")
    return message.SerializeToString()


class ViewBridge(Node):
    """Serves a rig's frames, previews, commands, status and liveliness to Foxglove clients until stopped."""

    def __init__(self, config: ViewConfig, on_ready: Callable[[str], None] | None = None) -> None:
        super().__init__(config.rig, config.node, "view", config.transport, config.status_period_s)
        self.config = config
        self.on_ready = on_ready
        self.context = foxglove.Context()
        self.url = ""
        # Every counter exists from the start: the status thread copies the dict while the pumps update it.
        self.counts: collections.Counter[str] = collections.Counter(
            {name: 0 for name in ("frames", "frames_served", "images", "commands", "statuses", "bad_payloads")})
        self._channels: dict[str, foxglove.Channel] = {}
        self._channel_lock = threading.Lock()
        self._image_period_ns = int(1e9 / config.image_rate_hz)
        self._last_image_ns = 0
        self._last_head = b""
        self._previews = PreviewEncoder()
        self._subscriptions = _Subscriptions(self._watched)
        rig = self.rig_name
        frame, command, status = keys.frame(rig), keys.command(rig), keys.status(rig)
        every = _Feed(self, frame, RINGS["frame"], self.take_frame, frame)
        self._feeds = {
            "frame": every if config.every_frame else _Poller(self, 1.0 / config.image_rate_hz, every),
            # Commands come at the loop's rate; unless every frame is asked for, the newest one per image period.
            "command": _Feed(self, command, RINGS["command"] if config.every_frame else 1,
                             self.take_as_sent(COMMAND, "commands"), command,
                             0.0 if config.every_frame else 1.0 / config.image_rate_hz),
            "status": _Feed(self, status, RINGS["status"], self.take_as_sent(STATUS, "statuses"),
                            keys.status(rig, self.name)),
        }
        self._watch = {"frame": (frame, preview_topic(frame)), "command": (command,)}
        """The feeds declared only while a client subscribes to one of their channels (status: always)."""
        self._wanted: set[str] = set()
        self._feeds_changed = threading.Event()

        self._cpu_at_ready = 0.0
        self._ready_at = 0.0

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        return dict(self.counts), {"subscriptions": float(self._subscriptions.count)}

    def channel(self, topic: str, kind: ChannelKind) -> foxglove.Channel:
        """The server's channel for ``topic``, advertised to clients the first time it is asked for."""
        found = self._channels.get(topic)
        if found is None:
            with self._channel_lock:
                found = self._channels.get(topic)
                if found is None:
                    schema = foxglove.Schema(name=kind.name, encoding=kind.schema_encoding, data=kind.schema_data)
                    found = foxglove.Channel(topic, schema=schema, message_encoding=kind.message_encoding,
                                             context=self.context)
                    self._channels[topic] = found
        return found

    # --- what each key becomes --------------------------------------------------------------

    def take_frame(self, topic: str, sample: zenoh.Sample, now_ns: int) -> None:
        """One frame: its header, J and controls on the frame channel, its image when a preview is due. The
        frame channel takes the frame's head (the sample's attachment, docs/protocol.md 3.1: every field but the
        image) as it came; the payload is read only for an image, or for a frame sent without a head."""
        head = sample.attachment
        if head is not None:
            head_bytes = head.to_bytes()
            if head_bytes == self._last_head:  # the same frame again: the plant's loop is waiting
                return
            self._last_head = head_bytes
        self.counts["frames"] += 1
        frames = self.channel(topic, FRAME)
        previews = self.channel(preview_topic(topic), RAW_IMAGE)
        image_due = now_ns - self._last_image_ns >= self._image_period_ns and previews.has_sinks()
        if image_due:
            frame = self._previews.decode(sample.payload.to_bytes())
            self._last_image_ns = now_ns
            previews.log(self._previews.image(frame.image, frame.publish_time_ns or now_ns), log_time=now_ns)
            self.counts["images"] += 1
        if frames.has_sinks():
            frames.log(head_bytes if head is not None else _head_of(sample.payload.to_bytes()), log_time=now_ns)
            self.counts["frames_served"] += 1

    def take_as_sent(self, kind: ChannelKind, counter: str) -> Callable[[str, zenoh.Sample, int], None]:
        """A key whose payloads go out as they came (commands, status), counted as ``counter``."""

        def take(topic: str, sample: zenoh.Sample, now_ns: int) -> None:
            self.counts[counter] += 1
            channel = self.channel(topic, kind)
            if channel.has_sinks():
                channel.log(sample.payload.to_bytes(), log_time=now_ns)

        return take

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        self.channel(keys.alive(self.rig_name).rsplit("/", 1)[0], LIVELINESS).log(
            json.dumps({"node": keys.node_of(key), "key": key, "alive": alive}).encode(), log_time=time.time_ns())

    # --- service ------------------------------------------------------------------------------

    def _watched(self, topic: str, subscriptions: int) -> None:
        """Frames and commands cross Zenoh to the view only while a client watches them: their subscriptions
        follow the clients' (the frame feed serves the frame and the preview channels), declared and undeclared
        by the feed thread, not on the server's."""
        for name, topics in self._watch.items():
            if topic in topics:
                wanted = sum(self._subscriptions.by_topic[t] for t in topics) > 0
                (self._wanted.add if wanted else self._wanted.discard)(name)
                self._feeds_changed.set()

    def _follow_watchers(self, session: zenoh.Session) -> None:
        while not self.stop_event.is_set():
            self._feeds_changed.wait(0.2)
            self._feeds_changed.clear()
            for name in self._watch:
                feed = self._feeds[name]
                if name in self._wanted and not feed.running and not self.stop_event.is_set():
                    feed.start(session)
                elif name not in self._wanted:
                    feed.stop()

    def _serve(self) -> foxglove.WebSocketServer:
        cfg = self.config
        try:
            return foxglove.start_server(name=f"powerbeam {self.rig_name}", host=cfg.host, port=cfg.port,
                                         context=self.context, server_listener=self._subscriptions,
                                         message_backlog_size=cfg.backlog)
        except RuntimeError as exc:
            raise ViewError(f"view: cannot serve on {cfg.host}:{cfg.port}: {exc}") from None

    def run(self) -> dict:
        session = self.open()
        server = follower = None
        try:
            server = self._serve()
            self.url = f"ws://{self.config.host}:{server.port}"
            rig = self.rig_name
            self._feeds["status"].start(session)
            follower = threading.Thread(target=self._follow_watchers, args=(session,), name="view-feeds",
                                        daemon=True)
            follower.start()
            self.declare(session.liveliness().declare_subscriber(keys.alive(rig), self._on_liveliness, history=True))
            for topic, kind in ((keys.frame(rig), FRAME), (preview_topic(keys.frame(rig)), RAW_IMAGE),
                                (keys.command(rig), COMMAND)):
                self.channel(topic, kind)
            self.state = NodeState.RUNNING
            self.announce()
            self._cpu_at_ready, self._ready_at = time.process_time(), time.monotonic()
            if self.on_ready:
                self.on_ready(self.url)
            self.stop_event.wait()
        finally:
            self.state = NodeState.STOPPED
            self.stop_event.set()
            if follower is not None:
                follower.join(timeout=5)
            for feed in self._feeds.values():
                feed.stop()
            self.close()
            if server is not None:
                self._stop(server)
        return self._summary()

    def _stop(self, server: foxglove.WebSocketServer) -> None:
        # foxglove-sdk 0.30's stop() waits for every client's close handshake, which a client that stopped
        # reading never completes: the process ends without it (the OS closes the sockets).
        stopper = threading.Thread(target=server.stop, name="view-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_WAIT_S)
        if stopper.is_alive():
            self.errors.append(f"a client did not close within {STOP_WAIT_S:g} s; its connection is dropped")

    def _summary(self) -> dict:
        summary = {"url": self.url, **dict(self.counts),
                   "serving_s": time.monotonic() - self._ready_at if self._ready_at else 0.0,
                   "cpu_s": time.process_time() - self._cpu_at_ready if self._ready_at else 0.0,
                   "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                   "pid": os.getpid(), "errors": list(self.errors)}
        if self.config.summary_path:
            write_json(self.config.summary_path, summary)
        return summary
