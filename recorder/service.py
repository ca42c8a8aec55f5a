"""The recorder service: every message under ``powerbeam/<rig>/**`` into MCAP.

A thin Zenoh shell around :class:`~recorder.writer.RecordingWriter`. The
subscriber callback only copies the payload and stamps the receive time
(log_time); parsing, compression and I/O happen on the writer's thread.
Liveliness changes are recorded on ``powerbeam/<rig>/alive``; when the plant
appears, its rig description is queried and stored as metadata (and as a
message on ``powerbeam/<rig>/info``).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from pydantic import AliasChoices, BaseModel, ConfigDict, Field

from protocol import keys
from protocol.codec import decode_rig_description
from protocol.errors import ProtocolError
from protocol.files import write_json
from protocol.node import Node, NodeState
from protocol.session import TransportConfig
from recorder.channels import RIG_DESCRIPTION
from recorder.writer import RecordingWriter, WriterConfig, metadata_strings, software_versions


class RecorderSettings(BaseModel):
    """What a user chooses for a recording: the ``[recorder]`` section of a ``powerbeam run`` config, and the base
    of :class:`RecorderServiceConfig` (the same fields under the same names; ``out``, the first name of
    ``path`` in a run config, is still read)."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    path: str = Field("run.mcap", validation_alias=AliasChoices("path", "out"))
    """The MCAP file (an existing one is never overwritten: run.1.mcap, ...)."""
    writer: WriterConfig = Field(default_factory=WriterConfig)
    """How the file is written (compression, chunks, rotation, queue)."""


class RecorderServiceConfig(RecorderSettings):
    """What the recorder service records and how (frozen; ``powerbeam record --config`` reads it as JSON): the
    :class:`RecorderSettings` and what the service itself needs (rig, expected nodes, transport, outputs)."""

    rig: str = keys.DEFAULT_RIG
    """The rig whose keys (``powerbeam/<rig>/**``) are recorded."""
    node: str = "recorder"
    """Node name (liveliness and status keys)."""
    run_config: dict[str, Any] = Field(default_factory=dict)
    """Stored as the ``run_config`` metadata record (``powerbeam run``: its whole RunConfig)."""
    drain_quiet_s: float = Field(0.3, ge=0)
    """On stop, wait until no frame or command arrived for this long (at most drain_max_s)."""
    drain_max_s: float = Field(3.0, ge=0)
    """At most this long draining on stop."""
    expect: tuple[str, ...] = ()
    """Nodes that must have registered the recorder's subscription before it announces itself."""
    expect_timeout_s: float = Field(30.0, ge=0)
    """Fail when an ``expect`` node did not answer within this long."""
    summary_path: str | None = None
    """Write the recording summary here as JSON on exit."""
    status_period_s: float = Field(1.0, gt=0)
    """Seconds between status messages."""
    transport: TransportConfig = Field(default_factory=TransportConfig)
    """Zenoh endpoints and mode."""


def fresh_path(path: Path) -> Path:
    """``path`` itself if free, else the first free ``stem.N.suffix``: a restarted recorder never overwrites."""
    if not path.exists():
        return path
    n = 1
    while True:
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not candidate.exists():
            return candidate
        n += 1


def describe_for_metadata(desc) -> dict[str, str]:
    out = {
        "rig": desc.rig, "scenario": desc.scenario, "num_channels": str(desc.num_channels),
        "channels": json.dumps([dataclasses.asdict(c) for c in desc.channels]),
        "image": json.dumps(dataclasses.asdict(desc.image)), "time_step_s": repr(desc.time_step_s),
        "timing_mode": desc.timing_mode.value, "frame_period_s": repr(desc.frame_period_s),
        "geometry": json.dumps(dataclasses.asdict(desc.geometry)), "metric": desc.metric,
        "config_json": desc.config_json, "software": desc.software, "seed": str(desc.seed),
    }
    return out


class RecorderService(Node):
    """Records a rig until stopped; returns the recording summary."""

    def __init__(self, config: RecorderServiceConfig) -> None:
        super().__init__(config.rig, config.node, "recorder", config.transport, config.status_period_s)
        self.config = config
        self.path = fresh_path(Path(config.path))
        self.writer: RecordingWriter | None = None
        self._last_data = time.monotonic()
        self._described = threading.Event()
        self.description = None

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        if self.writer is None:
            return {}, {}
        s = self.writer.summary()
        return ({"messages": s["messages"], "dropped": s["dropped"], "bytes": s["bytes"]},
                {"queued_bytes": float(self.writer.queued_bytes)})

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if payload == self.wake_token:
            return
        self.writer.submit(key, payload, now)
        if key.endswith(("/frame", "/command")):
            self._last_data = time.monotonic()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        node = keys.node_of(key)
        alive = sample.kind == zenoh.SampleKind.PUT
        self.writer.submit_liveliness(keys.alive(self.rig_name).rsplit("/", 1)[0], node, key, alive, time.time_ns())
        if alive and node == "plant":
            self._described.clear()
            threading.Thread(target=self._fetch_description, name="recorder-info", daemon=True).start()

    def _fetch_description(self) -> None:
        for _ in range(50):
            if self.stop_event.is_set() or self.session is None:
                return
            try:
                for reply in self.session.get(keys.info(self.rig_name), timeout=1.0):
                    if reply.ok is None:
                        continue
                    data = reply.ok.payload.to_bytes()
                    desc = decode_rig_description(data)
                    self.description = desc
                    self.writer.add_metadata("rig_description", describe_for_metadata(desc))
                    self.writer.submit(keys.info(self.rig_name), data, time.time_ns(), RIG_DESCRIPTION)
                    self._described.set()
                    return
            except ProtocolError as exc:
                self.errors.append(f"rig description: {exc}")
                return
            except Exception:
                pass
            time.sleep(0.1)

    def run(self) -> dict:
        cfg = self.config
        metadata = {
            "software": software_versions(),
            "run_config": metadata_strings(cfg.run_config),
            "recorder": {"rig": self.rig_name, "node": self.name, "compression": cfg.writer.compression,
                         "chunk_interval_s": repr(cfg.writer.chunk_interval_s)},
        }
        self.writer = RecordingWriter(self.path, cfg.writer, metadata)
        session = self.open()
        try:
            self.declare(session.declare_subscriber(keys.everything(self.rig_name), self._on_sample))
            self.declare(session.liveliness().declare_subscriber(keys.alive(self.rig_name), self._on_liveliness,
                                                                 history=True))
            if cfg.expect:
                self.wait_for_status_replies(list(cfg.expect), cfg.expect_timeout_s)
            self.state = NodeState.RUNNING
            self.announce()
            self.stop_event.wait()
            # Drain: whatever the plant and controller published before the stop is still arriving.
            deadline = time.monotonic() + cfg.drain_max_s
            while time.monotonic() - self._last_data < cfg.drain_quiet_s and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            self.state = NodeState.STOPPED
            self.close()
        summary = self.writer.close()
        if cfg.summary_path:
            write_json(cfg.summary_path, summary)
        return summary
