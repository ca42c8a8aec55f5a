"""What every powerbeam process does on the network besides its own job.

A :class:`Node` owns the Zenoh session, declares the node's liveliness token
(``powerbeam/<rig>/alive/<node>``), publishes its status periodically
(``powerbeam/<rig>/status/<node>``), turns SIGINT/SIGTERM into a clean stop, and
can wake its own blocked receive loop with a session-local sample. Services
(plant, controller, recorder) are thin shells built on it.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import os
import signal
import threading
import time
from collections.abc import Callable

import zenoh

from protocol import keys
from protocol.codec import encode_status
from protocol.errors import UserError
from protocol.messages import Status
from protocol.session import STATUS_QOS, TransportConfig


class NodeError(UserError, RuntimeError):
    """A node could not do its job (peer missing, timeout); the message says what and why."""


class NodeState(enum.StrEnum):
    """What a node reports in its status (and the plant in its rig description): docs/protocol.md."""

    STARTING = "starting"
    WAITING = "waiting"
    """The plant: no command for a while (lockstep) ; the controller: waiting for the plant or frames."""
    RUNNING = "running"
    SAFE = "safe"
    """The plant applies its safe command (free-run watchdog, or before the first valid command)."""
    FAULT = "fault"
    STOPPED = "stopped"


class RateMeter:
    """Events per second between two readings (a status gauge: frames/s, exchanges/s)."""

    def __init__(self) -> None:
        self._mark = (time.monotonic(), 0)
        self.rate = 0.0

    def update(self, count: int) -> float:
        """The rate of ``count`` (a running total) since the last call; also kept as :attr:`rate`."""
        now = time.monotonic()
        t0, n0 = self._mark
        if now > t0:
            self.rate = (count - n0) / (now - t0)
        self._mark = (now, count)
        return self.rate


class Node:
    """Session, presence, status and stop handling of one process."""

    def __init__(
        self, rig: str, name: str, role: str, transport: TransportConfig, status_period_s: float = 1.0
    ) -> None:
        self.rig_name = keys.check_name("rig", rig)
        self.name = keys.check_name("node", name)
        self.role = role
        self.transport = transport
        self.status_period_s = status_period_s
        self.stop_event = threading.Event()
        self.state = NodeState.STARTING
        self.errors: collections.deque[str] = collections.deque(maxlen=20)
        """The most recent error messages (bounded: a long run must not grow)."""
        # Local wake-up samples carry this token so they are never mistaken for remote data.
        self.wake_token = b"powerbeam-wake:" + os.urandom(16)
        self.session: zenoh.Session | None = None
        self._declarations = contextlib.ExitStack()
        """Every Zenoh declaration of this node, undeclared in reverse order by :meth:`close`."""
        self._status_pub = None
        self._status_thread: threading.Thread | None = None
        self._status_seq = 0
        self._status_lock = threading.Lock()
        """Status goes out from the status thread and, on events (a controller's phase switch), from the loop."""
        self._wake_keys: list[str] = []
        self.parent_pid: int | None = None
        """If set, the node stops when this process (its launcher) goes away."""

    # --- lifecycle -----------------------------------------------------------------

    def open(self) -> zenoh.Session:
        self.session = self.transport.open()
        self._status_pub = self.declare(
            self.session.declare_publisher(keys.status(self.rig_name, self.name), **STATUS_QOS))
        # The status key is also a queryable answering the current status: `powerbeam status`
        # uses it, and a reply proves the link from this node has processed earlier declarations.
        self.declare(self.session.declare_queryable(keys.status(self.rig_name, self.name), self._answer_status))
        return self.session

    def declare(self, entity):
        """Register a Zenoh declaration (publisher, subscriber, queryable, token) to be undeclared by
        :meth:`close`, after the declarations made after it; returns it."""
        self._declarations.callback(entity.undeclare)
        return entity

    def current_status(self) -> Status:
        counters, gauges = self.status_snapshot()
        return Status(node=self.name, role=self.role, state=self.state, publish_time_ns=time.time_ns(),
                      counters=counters, gauges=gauges, errors=tuple(self.errors)[-5:], seq=self._status_seq,
                      phase=self.status_phase())

    def _answer_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(keys.status(self.rig_name, self.name), encode_status(self.current_status()),
                        encoding=STATUS_QOS["encoding"])
        except Exception as exc:  # a reply to a vanished querier is not our failure
            self.errors.append(f"status query: {exc}")

    def wait_for_status_replies(self, names: list[str], timeout_s: float) -> None:
        """Query ``status/*`` until every named node replied, or raise :class:`NodeError`.

        Zenoh processes a link's messages in order, so a node's reply also proves it
        has registered this session's subscriptions declared before the query: after
        this, nothing those nodes publish can miss us.
        """
        assert self.session is not None
        replied: set[str] = set()
        deadline = time.monotonic() + timeout_s
        while not set(names) <= replied:
            if self.stop_event.is_set():
                raise NodeError("stopped while waiting for nodes")
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(set(names) - replied))
                raise NodeError(f"node(s) {missing} of rig {self.rig_name!r} did not answer within {timeout_s:g} s")
            for reply in self.session.get(keys.status(self.rig_name), timeout=0.5):
                if reply.ok is not None:
                    replied.add(keys.node_of(str(reply.ok.key_expr)))
            if not set(names) <= replied:
                time.sleep(0.05)

    def announce(self) -> None:
        """Declare the liveliness token and start the status thread (call when ready to serve)."""
        assert self.session is not None
        self.declare(self.session.liveliness().declare_token(keys.alive(self.rig_name, self.name)))
        self._status_thread = threading.Thread(target=self._status_loop, name=f"{self.name}-status", daemon=True)
        self._status_thread.start()

    def close(self) -> None:
        self.stop_event.set()
        if self._status_thread is not None:
            self._status_thread.join(timeout=2 * self.status_period_s + 1)
        if self.session is not None:
            try:
                self.publish_status()
            except Exception:
                pass
            self._status_pub = None
            try:
                self._declarations.close()
            finally:
                self.session.close()
                self.session = None

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a clean stop (only from the main thread)."""

        def handler(signum, _frame):
            self.request_stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def serve(self, parent_pid: int | None = None) -> object:
        """What a service command does: stop cleanly on SIGINT/SIGTERM (and when ``parent_pid``, the
        launcher, goes away), run the service's ``run()`` and return its result (a summary)."""
        self.parent_pid = parent_pid
        self.install_signal_handlers()
        return self.run_until_stopped(self.run)

    def run(self) -> object:
        """The service's job; services override it."""
        raise NotImplementedError

    def run_until_stopped(self, fn: Callable[[], object]) -> object:
        """Run ``fn`` in a worker thread while the main thread stays free for signals.

        Receive loops block inside Zenoh (outside the interpreter), where Python
        cannot run a signal handler; so the main thread waits here instead, turns
        SIGINT/SIGTERM or the death of the launcher into :meth:`request_stop`, and
        re-raises whatever the worker raised.
        """
        outcome: dict[str, object] = {}
        done = threading.Event()

        def work() -> None:
            try:
                outcome["value"] = fn()
            except BaseException as exc:  # re-raised in the main thread
                outcome["error"] = exc
            finally:
                done.set()

        worker = threading.Thread(target=work, name=f"{self.name}-loop")
        worker.start()
        while not done.wait(0.1):
            if self.parent_pid is not None and os.getppid() != self.parent_pid and not self.stop_event.is_set():
                self.request_stop()
        worker.join()
        if "error" in outcome:
            raise outcome["error"]  # type: ignore[misc]
        return outcome.get("value")

    def request_stop(self) -> None:
        self.stop_event.set()
        for key in self._wake_keys:
            self.wake(key)

    def wake_on_stop(self, key: str) -> None:
        """Register a key whose local receive loop must be woken when a stop is requested."""
        self._wake_keys.append(key)

    def wake(self, key: str) -> None:
        """Deliver the wake token to this session's own subscribers of ``key`` only."""
        if self.session is not None:
            try:
                self.session.put(key, self.wake_token, allowed_destination=zenoh.Locality.SESSION_LOCAL)
            except Exception:
                pass

    # --- status ----------------------------------------------------------------------

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        """Counters and gauges for the status message; services override this."""
        return {}, {}

    def status_phase(self) -> str:
        """The phase the status message names (controllers: their phase); services override this."""
        return ""

    def publish_status(self) -> None:
        if self._status_pub is None:
            return
        with self._status_lock:
            self._status_seq += 1
            self.update_rates()
            self._status_pub.put(encode_status(self.current_status()))

    def update_rates(self) -> None:  # noqa: B027 - optional hook
        """Recompute rate gauges; called once per status period (not by status queries)."""

    def _status_loop(self) -> None:
        while not self.stop_event.wait(self.status_period_s):
            try:
                self.publish_status()
            except Exception as exc:  # the session may be closing under us
                if not self.stop_event.is_set():
                    self.errors.append(f"status: {exc}")

    # --- presence ------------------------------------------------------------------

    def wait_for_nodes(self, names: list[str], timeout_s: float, on_tick: Callable[[], None] | None = None) -> None:
        """Block until every named node of this rig has a liveliness token, or raise :class:`NodeError`."""
        assert self.session is not None
        seen: set[str] = set()
        lock = threading.Condition()

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                node = keys.node_of(str(sample.key_expr))
                if sample.kind == zenoh.SampleKind.PUT:
                    seen.add(node)
                else:
                    seen.discard(node)
                lock.notify_all()

        sub = self.session.liveliness().declare_subscriber(keys.alive(self.rig_name), on_sample, history=True)
        deadline = time.monotonic() + timeout_s
        try:
            with lock:
                while not set(names) <= seen:
                    left = deadline - time.monotonic()
                    if left <= 0 or self.stop_event.is_set():
                        missing = ", ".join(sorted(set(names) - seen))
                        if self.stop_event.is_set():
                            raise NodeError("stopped while waiting for nodes")
                        raise NodeError(
                            f"node(s) {missing} of rig {self.rig_name!r} not found within {timeout_s:g} s "
                            f"(endpoints: {', '.join(self.transport.connect) or 'none'})"
                        )
                    lock.wait(min(left, 0.1))
                    if on_tick:
                        on_tick()
        finally:
            sub.undeclare()
