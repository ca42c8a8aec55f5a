"""``powerbeam replay``: republish a recording onto Zenoh (re-running a controller on it: powerbeam.reevaluate).

Republishing keeps the original relative timing (log times, scaled by
``speed``; ``None`` = as fast as possible) and byte-identical payloads, on the
recorded keys or under a renamed rig. Liveliness and the rig description (a
queryable's reply) are recorded for the record, not republished.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from protocol import keys
from protocol.node import Node
from protocol.session import COMMAND_QOS, FRAME_QOS, STATUS_QOS, TransportConfig
from recorder.reading import RecordingError, RecordingScan

NOT_REPUBLISHED = ("*/alive", "*/info")


def rename_rig(topic: str, rig: str | None) -> str:
    if not rig:
        return topic
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != keys.ROOT:
        return topic
    return f"{keys.ROOT}/{keys.check_name('rig', rig)}/{parts[2]}"


def _recorded_rig(scan: RecordingScan) -> str | None:
    for msg in scan.messages():
        parts = msg.topic.split("/")
        if len(parts) > 2 and parts[0] == keys.ROOT:
            return parts[1]
    return None


def _qos_for(topic: str) -> dict:
    leaf = topic.split("/")[2] if topic.count("/") >= 2 else ""
    return {"frame": FRAME_QOS, "command": COMMAND_QOS, "status": STATUS_QOS}.get(leaf, {})


def republish(
    path: str | Path,
    transport: TransportConfig,
    *,
    speed: float | None = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    rig: str | None = None,
    stop: Callable[[], bool] = lambda: False,
    on_message: Callable[[int], None] | None = None,
    wait_for: tuple[str, ...] = (),
    wait_timeout_s: float = 30.0,
    node_name: str = "replay",
) -> dict:
    """Publish the recording's messages with their relative timing; returns counts per topic, and for the last
    pass the wall time from its first message to its last (``elapsed_s``) and the recorded span (``recorded_s``).

    The replay is a node of the target rig (liveliness ``alive/replay``); with
    ``wait_for`` it starts only when those nodes are alive, so they miss nothing.
    """
    import fnmatch

    if speed is not None and speed <= 0:
        raise RecordingError(f"speed must be > 0 (or max), got {speed}")
    scan = RecordingScan(path)  # fail on a bad file before touching the network
    target_rig = rig or _recorded_rig(scan) or keys.DEFAULT_RIG
    node = Node(target_rig, node_name, "replay", transport)
    session = node.open()
    node.announce()
    if wait_for:
        node.wait_for_nodes(list(wait_for), wait_timeout_s)
    publishers: dict[str, object] = {}
    counts: dict[str, int] = {}
    passes = 0
    elapsed_s = recorded_s = 0.0
    try:
        while True:
            scan = RecordingScan(path)
            first_log: int | None = None
            t0 = time.perf_counter()
            for msg in scan.messages(topics):
                if stop():
                    return {"published": counts, "passes": passes}
                if any(fnmatch.fnmatchcase(msg.topic, p) for p in NOT_REPUBLISHED):
                    continue
                if first_log is None:
                    first_log = msg.log_time
                last_log = msg.log_time
                if speed is not None:
                    due = t0 + (msg.log_time - first_log) / 1e9 / speed
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                key = rename_rig(msg.topic, rig)
                pub = publishers.get(key)
                if pub is None:
                    pub = publishers[key] = session.declare_publisher(key, **_qos_for(key))
                pub.put(msg.data)
                counts[key] = counts.get(key, 0) + 1
                if on_message:
                    on_message(sum(counts.values()))
            passes += 1
            if first_log is None:
                raise RecordingError(f"{path}: no messages to replay ({scan.stop_reason or 'empty recording'})")
            # The last pass's own clock: what --speed did, measured where it is applied.
            elapsed_s, recorded_s = time.perf_counter() - t0, (last_log - first_log) / 1e9
            if not loop:
                break
    finally:
        for pub in publishers.values():
            pub.undeclare()
        node.close()
    return {"published": counts, "passes": passes, "complete": scan.complete, "stop_reason": scan.stop_reason,
            "elapsed_s": elapsed_s, "recorded_s": recorded_s}
