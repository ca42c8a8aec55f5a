"""Zenoh session configuration and the QoS of each key (docs/protocol.md, "QoS").

The embedded default is hermetic: peer mode, multicast scouting off, and only
the endpoints given explicitly. The same services run across machines by
passing ``connect``/``listen`` endpoints or a Zenoh config file.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from protocol.errors import UserError


class ZenohMode(StrEnum):
    """Zenoh session modes (``ZenohMode.PEER == "peer"``)."""

    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


class ZenohThreads(StrEnum):
    """The threads of Zenoh's runtimes in a process (Zenoh reads them once, when the process opens its first
    session; the environment variable ``ZENOH_RUNTIME``, when set, is Zenoh's own setting and wins)."""

    SHARED = "shared"
    """One worker thread runs all of Zenoh's runtimes (receive, transmit, accept, application, network): on a
    few cores a frame's way from the socket to the subscriber's queue changes threads less often. Measured on
    2 cores: ``powerbeam run`` 1.08-1.14x the exchanges/s of Zenoh's threads (1.34x on a loaded machine), the
    raw ping-pong faster still (docs/benchmarks.md)."""
    ZENOH = "zenoh"
    """Zenoh's defaults: a thread each for accept, application, network and transmit, two for receive."""


MODES = tuple(m.value for m in ZenohMode)
_RUNTIMES = {ZenohThreads.SHARED: "(rx: (worker_threads: 1), tx: (handover: rx), acc: (handover: rx), "
                                  "app: (handover: rx), net: (handover: rx))"}
"""``ZENOH_RUNTIME`` (RON, zenoh-runtime's syntax) of each setting; Zenoh's defaults need none."""
_threads_in_effect: str | None = None
"""The Zenoh threads of this process, decided by its first session (see :func:`zenoh_threads`)."""
_first_open = threading.Lock()
"""Held while the process's first session opens: the environment variable is set for that open only."""


def zenoh_threads() -> str | None:
    """The Zenoh threads this process runs: a :class:`ZenohThreads` value, ``ZENOH_RUNTIME=...`` when the
    environment set them, or None before the first session. (Every session of the project opens through
    :meth:`TransportConfig.open`; code that started Zenoh's runtimes before it, e.g. by its own ``zenoh.open``,
    runs whatever threads it had then.)"""
    return _threads_in_effect


def _open_first(conf: zenoh.Config, threads: ZenohThreads) -> zenoh.Session:
    """Open the process's first session with ``threads``; the environment is left as it was, so the
    processes this one starts choose their own."""
    global _threads_in_effect
    if _threads_in_effect is not None:  # another thread opened the first session meanwhile
        return zenoh.open(conf)
    given = os.environ.get("ZENOH_RUNTIME")
    if given is not None:
        _threads_in_effect = f"ZENOH_RUNTIME={given}"
        return zenoh.open(conf)
    runtime = _RUNTIMES.get(threads)
    # Zenoh reads the variable once, when this first open starts its runtimes (even if the open then fails).
    _threads_in_effect = threads.value
    if runtime is None:
        return zenoh.open(conf)
    os.environ["ZENOH_RUNTIME"] = runtime
    try:
        return zenoh.open(conf)
    finally:
        del os.environ["ZENOH_RUNTIME"]


class TransportConfigError(UserError, ValueError):
    """A transport setting that Zenoh cannot use (bad endpoint, missing file, bad mode)."""


class TransportConfig(BaseModel):
    """Where a node listens and whom it connects to (frozen: a service's transport never changes under it)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: ZenohMode = ZenohMode.PEER
    """Zenoh session mode (peer by default: no router needed on one machine)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``tcp/0.0.0.0:7447``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/10.0.0.2:7447``."""
    config_file: str | None = None
    """A Zenoh JSON5 config file (TLS, access control); the fields above override its endpoints."""
    multicast_scouting: bool = False
    """Zenoh's multicast discovery (off: only explicit endpoints, the hermetic default)."""
    lease_ms: int | None = 3000
    """Zenoh lease: a silent peer is declared gone after this long (Zenoh's default is 10 s)."""
    block_close_ms: int | None = 1000
    """A link whose send queue stays blocked this long is closed (Zenoh's default is 5 s). Frames and
    commands use BLOCK congestion control, so a dead subscriber would otherwise stall the plant."""
    extra: dict[str, Any] = Field(default_factory=dict)
    """Further ``insert_json5`` settings, path -> JSON value (e.g. TLS or access control)."""
    threads: ZenohThreads = ZenohThreads.SHARED
    """Zenoh's threads in this process (:class:`ZenohThreads`): the process's first session decides them."""

    def to_zenoh(self) -> zenoh.Config:
        """Build the Zenoh config; raise :class:`TransportConfigError` with a clear message if invalid."""
        try:
            if self.config_file:
                path = Path(self.config_file)
                if not path.is_file():
                    raise TransportConfigError(f"Zenoh config file not found: {path}")
                conf = zenoh.Config.from_file(str(path))
            else:
                conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode.value))
            if not self.config_file or not self.multicast_scouting:
                conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
                # Fast reconnection: a restarted peer is found again within ~0.1-1 s.
                conf.insert_json5(
                    "connect/retry",
                    json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
                )
            if self.lease_ms is not None:
                conf.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
            if self.block_close_ms is not None:
                conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                                  json.dumps(self.block_close_ms * 1000))
            for key, value in self.extra.items():
                conf.insert_json5(key, json.dumps(value))
        except TransportConfigError:
            raise
        except Exception as exc:  # zenoh raises ZError/ValueError with its own text
            raise TransportConfigError(f"invalid Zenoh configuration: {exc}") from None
        return conf

    def open(self) -> zenoh.Session:
        """Open a session; raise :class:`TransportConfigError` if Zenoh refuses (e.g. port in use)."""
        conf = self.to_zenoh()
        try:
            if _threads_in_effect is not None:
                return zenoh.open(conf)
            with _first_open:
                return _open_first(conf, self.threads)
        except BaseException as exc:
            # A ZENOH_RUNTIME that Zenoh cannot parse panics in Rust: pyo3's PanicException is no Exception.
            if not isinstance(exc, Exception) and type(exc).__name__ != "PanicException":
                raise
            where = ", ".join(self.listen) or "no listen endpoint"
            raise TransportConfigError(f"cannot open Zenoh session ({where}): {exc}") from None


def loopback(port: int) -> str:
    """The TCP loopback endpoint of a port."""
    return f"tcp/127.0.0.1:{port}"


# --- QoS per key: one place, so plant, controller, recorder and docs agree ----------

FRAME_QOS = dict(
    encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.Frame"),
    congestion_control=zenoh.CongestionControl.BLOCK,
    priority=zenoh.Priority.DATA_HIGH,
    express=True,
    reliability=zenoh.Reliability.RELIABLE,
)
COMMAND_QOS = dict(
    encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.Command"),
    congestion_control=zenoh.CongestionControl.BLOCK,
    priority=zenoh.Priority.REAL_TIME,
    express=True,
    reliability=zenoh.Reliability.RELIABLE,
)
STATUS_QOS = dict(
    encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.Status"),
    congestion_control=zenoh.CongestionControl.DROP,
    priority=zenoh.Priority.DATA_LOW,
    express=False,
    reliability=zenoh.Reliability.RELIABLE,
)
INFO_ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.RigDescription")
CONTROL_REQUEST_ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.ControlRequest")
CONTROL_REPLY_ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("powerbeam.v1.ControlReply")


class WaitConfig(BaseModel):
    """How a loop waits for its next sample (issue 16): block in ``recv`` (default), or spin on ``try_recv`` for
    up to ``spin_us`` first, and optionally pinned to CPUs. Real-time AO controllers (DARC, CACAO) busy-wait on
    pinned cores; in lockstep only one side works at a time, so on two cores a spinning side costs the other
    nothing but the core it already has."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    spin_us: float = Field(0.0, ge=0)
    """Spin on ``try_recv`` for up to this long before blocking (0: block at once)."""
    cpus: tuple[int, ...] = ()
    """Pin the process to these CPUs (``os.sched_setaffinity``; empty: leave it to the OS)."""

    def apply_affinity(self) -> None:
        """Pin this process to ``cpus`` (TransportConfigError if the OS refuses, e.g. a CPU that is not there)."""
        if self.cpus:
            try:
                os.sched_setaffinity(0, set(self.cpus))
            except (OSError, ValueError) as exc:
                raise TransportConfigError(f"cannot pin the process to CPUs {list(self.cpus)}: {exc}") from None

    def receiver(self, handler) -> Callable[[], Any]:
        """The handler's blocking ``recv``, or a ``recv`` that spins on ``try_recv`` for ``spin_us`` first."""
        if self.spin_us <= 0:
            return handler.recv
        spin_ns = int(self.spin_us * 1000)
        try_recv, recv, clock = handler.try_recv, handler.recv, time.perf_counter_ns

        def receive():
            deadline = clock() + spin_ns
            while clock() < deadline:
                sample = try_recv()
                if sample is not None:
                    return sample
            return recv()

        return receive

    def describe(self) -> str:
        where = f", pinned to CPUs {list(self.cpus)}" if self.cpus else ""
        return (f"spin {self.spin_us:g} us, then block" if self.spin_us > 0 else "block") + where
