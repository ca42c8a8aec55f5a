"""The raw Zenoh ping-pong: the transport floor the HIL loop is compared with.

Two processes, the same session configuration and QoS as the services: the
ping side publishes a command-sized payload on ``.../ping`` with the command QoS,
the pong side answers each with a freshly written frame-sized payload on ``.../pong``
with the frame QoS (a new buffer of the real size every exchange, as the plant's
encoder makes one). Both sides read the payload out of Zenoh (``to_bytes``), as any
real receiver must, and do nothing else. The RTT spans what the controller's does:
from handing the ping to Zenoh to having the pong's sample, before its bytes are read.
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from protocol import keys
from protocol.files import write_json
from protocol.latency import latency_summary
from protocol.node import Node
from protocol.session import COMMAND_QOS, FRAME_QOS, TransportConfig, WaitConfig, zenoh_threads


def _keys(rig: str) -> tuple[str, str]:
    return f"{keys.prefix(rig)}/bench/ping", f"{keys.prefix(rig)}/bench/pong"


def run_pong(rig: str, transport: TransportConfig, reply_bytes: int, wait: WaitConfig | None = None,
             head_bytes: int = 0) -> int:
    """Answer every ping with ``reply_bytes`` bytes (and ``head_bytes`` attached, when > 0) until stopped;
    returns the number answered."""
    wait = wait or WaitConfig()
    wait.apply_affinity()
    node = Node(rig, "pong", "bench", transport)
    ping_key, pong_key = _keys(rig)
    session = node.open()
    answered = 0
    try:
        pub = session.declare_publisher(pong_key, **FRAME_QOS)
        sub = session.declare_subscriber(ping_key, zenoh.handlers.FifoChannel(1024))
        node.wake_on_stop(ping_key)
        node.announce()
        template = np.arange(reply_bytes, dtype=np.uint8)
        head = bytes(head_bytes) if head_bytes > 0 else None
        receive = wait.receiver(sub)

        def loop() -> None:
            nonlocal answered
            while not node.stop_event.is_set():
                data = receive().payload.to_bytes()
                if data == node.wake_token:
                    continue
                pub.put(template.tobytes(), attachment=head)  # a fresh buffer each time, like an encoded frame
                answered += 1

        node.install_signal_handlers()
        node.run_until_stopped(loop)
    finally:
        node.close()
    return answered


def run_ping(rig: str, transport: TransportConfig, ping_bytes: int, duration_s: float, warmup: int = 200,
             wait_timeout_s: float = 30.0, out: str | None = None, wait: WaitConfig | None = None) -> dict:
    """Ping for ``duration_s`` after a warm-up; returns the RTT samples' summary (and writes it to ``out``)."""
    wait = wait or WaitConfig()
    wait.apply_affinity()
    node = Node(rig, "ping", "bench", transport)
    ping_key, pong_key = _keys(rig)
    session = node.open()
    try:
        pub = session.declare_publisher(ping_key, **COMMAND_QOS)
        sub = session.declare_subscriber(pong_key, zenoh.handlers.FifoChannel(1024))
        node.announce()
        node.wait_for_nodes(["pong"], wait_timeout_s)
        node.wait_for_status_replies(["pong"], wait_timeout_s)
        payload = bytes(ping_bytes)
        receive = wait.receiver(sub)
        rtts = []
        heads = 0
        end = None
        i = 0
        t_start = time.perf_counter()
        while end is None or time.perf_counter() < end:
            t0 = time.perf_counter_ns()
            pub.put(payload)
            sample = receive()
            t1 = time.perf_counter_ns()
            head = sample.attachment
            (sample.payload if head is None else head).to_bytes()
            heads += head is not None
            i += 1
            if i == warmup:
                end = time.perf_counter() + duration_s
                t_start = time.perf_counter()
            elif i > warmup:
                rtts.append(t1 - t0)
        wall = time.perf_counter() - t_start
    finally:
        node.close()
    samples = np.asarray(rtts, dtype=np.float64)
    summary = latency_summary(samples)
    summary.update(exchanges=int(samples.size), exchanges_per_s=samples.size / wall if wall > 0 else 0.0,
                   overruns=None, ping_bytes=ping_bytes, zenoh_threads=zenoh_threads(), frames_from_head=heads)
    if out:
        write_json(out, {"summary": summary, "rtt_us": (samples / 1e3).tolist()}, indent=None)
    return summary
