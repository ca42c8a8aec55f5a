"""The controller service: a thin Zenoh shell stepping a controller on the plant's frames.

It waits for the plant (and any other required node) to be alive, queries the
rig description, builds the controller for it, and closes the loop: each frame
that answers its last command is decoded, handed to the controller, and the
next command is published. Every exchange is timed against a compute budget
(frame received -> command published); overruns are counted and reported.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import numpy as np
import zenoh
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, field_validator

from controller.core import ControllerCore, FrameAccounting
from controller.registry import ControllerName, build_controller, controller_info, load_saved
from protocol import keys
from protocol.codec import (
    FrameDecoder,
    decode_control_request,
    decode_frame_head,
    decode_rig_description,
    encode_command,
    encode_control_reply,
)
from protocol.errors import ProtocolError
from protocol.files import write_json
from protocol.latency import StageClock, latency_summary
from protocol.messages import ControlReply, ControlRequest, RigDescription, TimingMode
from protocol.node import Node, NodeError, NodeState, RateMeter
from protocol.session import COMMAND_QOS, CONTROL_REPLY_ENCODING, TransportConfig, WaitConfig, zenoh_threads

CONTROLLER_STAGES = ("copy", "parse", "step", "encode", "put")
"""A controller exchange: frame bytes out of the sample, decode and frame accounting, the controller's step,
command encode, Zenoh put (the RTT span starts before the put)."""


def newest_sample(frames, wake_token: bytes) -> tuple[Any, int]:
    """The newest frame sample queued in ``frames`` (None if none) and how many frames were queued: in free
    run older frames are stale by definition, so only the newest is read; wake-up tokens are not frames."""
    newest, queued = None, 0
    while (sample := frames.try_recv()) is not None:
        data = sample.payload
        if sample.attachment is not None or len(data) != len(wake_token) or data.to_bytes() != wake_token:
            newest = sample
            queued += 1
    return newest, queued


def frame_bytes(sample, uses_image: bool) -> tuple[bytes | None, bytes]:
    """(head, payload) to decode a frame sample from: its head (the attachment) when the controller reads no
    pixels and the plant sent one, else its payload, copied out of Zenoh (docs/protocol.md, section 3.1)."""
    head = None if uses_image else sample.attachment
    if head is None:
        return None, sample.payload.to_bytes()
    return head.to_bytes(), b""


class ControllerSettings(BaseModel):
    """What a user chooses for a controller's run: the ``[controller]`` section of a ``powerbeam run`` config,
    and the base of :class:`ControllerServiceConfig` (the same fields under the same names). The names of the
    service's first JSON configs (``controller``, ``overrides``, ``load_path``, ``save_path``) are still read."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    name: ControllerName = Field(ControllerName.SPGD, validation_alias=AliasChoices("name", "controller"))
    """The controller (controller.registry.CONTROLLERS)."""
    settings: dict[str, Any] = Field(default_factory=dict, validation_alias=AliasChoices("settings", "overrides"))
    """Controller settings over its defaults for the rig (``--set KEY=VALUE``)."""
    exchanges: int | None = Field(3000, ge=1)
    """Command/frame exchanges (an SPGD update takes two); None: until ``duration_s`` or stopped (0 is read as
    None: TOML has no null)."""
    train_exchanges: int | None = Field(None, ge=0)
    """Learning controllers: train for this many exchanges, then infer (the AI's ``train_exchanges``)."""
    budget_us: float | None = Field(None, gt=0)
    """Compute budget per exchange (frame received -> next command encoded); None: 500 us, or 2500 us
    for learning controllers (whose network inference alone takes about a millisecond)."""
    duration_s: float | None = Field(None, gt=0)
    """Stop after this many seconds of loop (whichever comes first with ``exchanges``)."""
    load: str | None = Field(None, validation_alias=AliasChoices("load", "load_path"))
    """Start from a saved learning controller (its config and weights) instead of a fresh one."""
    save: str | None = Field(None, validation_alias=AliasChoices("save", "save_path"))
    """Save the learning controller's state here when the run ends."""

    @field_validator("exchanges", mode="before")
    @classmethod
    def _unbounded(cls, value: Any) -> Any:
        return None if value == 0 else value

    def overrides(self) -> dict[str, Any]:
        """The settings the controller is built with (``train_exchanges`` is the AI's ``train_exchanges``)."""
        out = dict(self.settings)
        if self.train_exchanges is not None:
            out["train_exchanges"] = self.train_exchanges
        return out


class ControllerServiceConfig(ControllerSettings):
    """Which controller the service runs and how (frozen; ``powerbeam controller --config`` reads it as JSON):
    the :class:`ControllerSettings` and what the service itself needs (rig, transport, waits, outputs)."""

    rig: str = keys.DEFAULT_RIG
    """The rig's name: its keys are ``powerbeam/<rig>/...``."""
    node: str = "controller"
    """Node name (liveliness, status and control keys)."""
    seed: int = Field(0, ge=0)
    """Seed of the controller (perturbations, network weights)."""
    wait_for: tuple[str, ...] = ()
    """Nodes besides the plant that must be alive before the loop starts (e.g. the recorder)."""
    wait_timeout_s: float = Field(30.0, ge=0)
    """Fail when the plant (or a ``wait_for`` node) is not alive within this long."""
    frame_timeout_s: float = Field(1.0, gt=0)
    """Resend the last command when no frame answered it within this time (the loop is then broken)."""
    give_up_s: float = Field(0.0, ge=0)
    """Fail when no frame at all arrived for this long; 0 = wait for the plant forever (and say so in status)."""
    warmup_exchanges: int = Field(0, ge=0)
    """Iterations at the start left out of the latency statistics."""
    samples_path: str | None = None
    """Write every RTT sample (ns) as JSON here (for histograms)."""
    status_period_s: float = Field(1.0, gt=0)
    """Seconds between status messages."""
    summary_path: str | None = None
    """Write the run summary here as JSON (atomically) when the run ends."""
    transport: TransportConfig = Field(default_factory=TransportConfig)
    """Zenoh endpoints and mode."""
    wait: WaitConfig = Field(default_factory=WaitConfig)
    """How the loop waits for frames (block, or spin first; CPU affinity)."""


class ControllerService(Node):
    """Closes the loop over Zenoh for a fixed number of exchanges (or until stopped)."""

    def __init__(self, config: ControllerServiceConfig) -> None:
        super().__init__(config.rig, config.node, "controller", config.transport, config.status_period_s)
        self.config = config
        self.core: ControllerCore | None = None
        self.description: RigDescription | None = None
        self.protocol_errors = 0
        self.resends = 0
        self.frames_from_head = 0
        """Frames read from their head (the sample's attachment) instead of their payload."""
        self.frames = FrameAccounting()
        self.loop_breaks = 0
        self.loop_broken = False
        self.exchange_rate = RateMeter()
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._last_activity = time.monotonic()
        self._plant_present = threading.Event()
        self._phase = ""
        self._rtt_seen = 0
        self._rtt_gauges: dict[str, float] = {}
        self.stages = StageClock(CONTROLLER_STAGES)
        """Where a controller's exchange goes after the warm-up (docs/benchmarks.md, "Where the time goes")."""

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        if self.core is None:
            return {}, {}
        stats = self.core.stats
        counters = {
            "exchanges": stats.exchanges,
            "overruns": stats.overruns,
            "stale_frames": self.core.stale_frames,
            "safe_frames": self.core.safe_frames,
            "protocol_errors": self.protocol_errors,
            "resends": self.resends,
            "frames_from_head": self.frames_from_head,
            "updates": self.core.controller.updates,
            "frames_missed": self.frames.missed,
            "duplicate_frames": self.frames.duplicates,
            "late_frames": self.frames.late,
            "plant_restarts": self.frames.restarts,
            "loop_breaks": self.loop_breaks,
        }
        gauges = dict(self.core.controller.status())
        gauges["exchange_rate_hz"] = self.exchange_rate.rate
        if stats.metric_count:
            gauges["metric"] = stats.last_metric
        gauges.update(self._rtt_gauges)
        return counters, gauges

    def status_phase(self) -> str:
        return self.core.controller.phase if self.core is not None else ""

    def _recent_rtt(self) -> dict[str, float]:
        """``rtt_p50_us`` / ``rtt_p99_us`` of the round trips since the previous status message (none: no gauges)."""
        stats = self.core.stats
        count, ring = stats.rtt.count, stats.recent_rtt_ns
        new = min(count - self._rtt_seen, ring.size)
        self._rtt_seen = count
        if new <= 0:
            return {}
        recent = latency_summary(ring[np.arange(count - new, count) % ring.size])
        return {key: recent[key] for key in ("rtt_p50_us", "rtt_p99_us")}

    def update_rates(self) -> None:
        if self.core is None:
            return
        self.exchange_rate.update(self.core.stats.exchanges)
        self._rtt_gauges = self._recent_rtt()

    def query_info(self, timeout_s: float = 5.0) -> RigDescription:
        """Ask the plant's ``info`` queryable for the rig description."""
        deadline = time.monotonic() + timeout_s
        last_error = "no reply"
        while time.monotonic() < deadline:
            for reply in self.session.get(keys.info(self.rig_name), timeout=min(2.0, timeout_s)):
                if reply.ok is not None:
                    return decode_rig_description(reply.ok.payload.to_bytes())
                last_error = reply.err.payload.to_string() if reply.err is not None else last_error
            time.sleep(0.05)
        raise NodeError(f"rig {self.rig_name!r}: no rig description from the plant ({last_error})")

    def _watch_plant(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._plant_present.set()
        else:
            self._plant_present.clear()
            self.errors.append("plant left the network")
            self.wake(keys.frame(self.rig_name))

    # --- runtime control (docs/protocol.md, "Control") ------------------------------------

    def _on_control_query(self, query: zenoh.Query) -> None:
        # Requests are applied by the loop thread between exchanges; the reply is sent from there.
        self._requests.put(query)
        self.wake(keys.frame(self.rig_name))

    def _serve_requests(self) -> None:
        while True:
            try:
                query = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                reply = self.handle_control(decode_control_request(payload))
            except ProtocolError as exc:
                reply = ControlReply(ok=False, message=str(exc))
            try:
                query.reply(keys.control(self.rig_name, self.name), encode_control_reply(reply),
                            encoding=CONTROL_REPLY_ENCODING)
            except Exception as exc:  # the asker may be gone
                self.errors.append(f"control reply: {exc}")

    def handle_control(self, request: ControlRequest) -> ControlReply:
        """Apply a runtime request to the controller: status, training on/off, save, load."""
        core = self.core
        if core is None:
            return ControlReply(ok=False, message="the controller has not started its loop yet")
        c = core.controller
        message = ""
        try:
            if request.action == "train":
                c.set_training(request.training)
                message = f"training {'on' if request.training else 'off'}"
            elif request.action == "save":
                c.save(request.path)
                message = f"saved to {request.path}"
            elif request.action == "load":
                loaded = self._load_controller(request.path)
                core.replace_controller(loaded)
                c = loaded
                message = f"loaded {request.path}"
        except (NotImplementedError, ValueError, OSError, RuntimeError) as exc:
            return ControlReply(ok=False, message=str(exc), controller=c.name, phase=c.phase, training=c.training)
        return ControlReply(ok=True, message=message or "ok", controller=c.name, phase=c.phase,
                            training=c.training, values=dict(c.status()))

    def _load_controller(self, path: str):
        """A saved controller (controller.registry.load_saved), with this run's settings (e.g.
        train_exchanges) applied over its own."""
        return load_saved(path, getattr(self, "_overrides", self.config.overrides()))

    def _break_loop(self, why: str) -> None:
        if not self.loop_broken:
            self.loop_broken = True
            self.loop_breaks += 1
            self.state = NodeState.WAITING
            self.errors.append(f"loop broken: {why}")
            self.core.controller.on_loop_broken()

    def _restore_loop(self) -> None:
        if self.loop_broken:
            self.loop_broken = False
            self.state = NodeState.RUNNING
            self.core.controller.on_loop_restored()

    def _watchdog(self) -> None:
        # Wakes the blocking receive loop so it can resend or give up; it never touches the controller.
        period = self.config.frame_timeout_s / 4
        while not self.stop_event.wait(period):
            if time.monotonic() - self._last_activity > self.config.frame_timeout_s:
                self.wake(keys.frame(self.rig_name))

    def run(self) -> dict:
        """Run the loop and return the summary (also written to ``summary_path`` if set)."""
        cfg = self.config
        cfg.wait.apply_affinity()
        session = self.open()
        try:
            frames = self.declare(
                session.declare_subscriber(keys.frame(self.rig_name), zenoh.handlers.FifoChannel(1024)))
            commands = self.declare(session.declare_publisher(keys.command(self.rig_name), **COMMAND_QOS))
            self.wake_on_stop(keys.frame(self.rig_name))
            self.declare(session.liveliness().declare_subscriber(
                keys.alive(self.rig_name, "plant"), self._watch_plant, history=True))
            self.announce()
            self.wait_for_nodes(["plant", *cfg.wait_for], cfg.wait_timeout_s)
            self.declare(session.declare_queryable(keys.control(self.rig_name, self.name), self._on_control_query))
            desc = self.query_info()
            self.description = desc
            overrides = cfg.overrides()
            if controller_info(cfg.name).learns or cfg.load:
                # One torch thread: the plant (and the recorder) need the other cores, and idle OpenMP
                # workers spin-wait on them between steps.
                overrides.setdefault("threads", 1)
            self._overrides = overrides
            if cfg.load:
                controller = self._load_controller(cfg.load)
            else:
                controller = build_controller(cfg.name, desc, overrides, cfg.seed)
            self.core = core = ControllerCore(controller, desc)
            self.budget_us = cfg.budget_us if cfg.budget_us is not None else (2500.0 if controller.learns else 500.0)
            self.state = NodeState.RUNNING
            summary = self._loop(frames, commands, core, desc)
            self._serve_requests()
            if cfg.save:
                core.controller.save(cfg.save)
        finally:
            self.state = NodeState.STOPPED
            self.close()
        summary.update(
            controller=cfg.name,
            scenario=desc.scenario,
            mode=desc.timing_mode.value,
            seed=cfg.seed,
            budget_us=self.budget_us,
            stale_frames=core.stale_frames,
            safe_frames=core.safe_frames,
            protocol_errors=self.protocol_errors,
            resends=self.resends,
            frames_from_head=self.frames_from_head,
            frames_missed=self.frames.missed,
            duplicate_frames=self.frames.duplicates,
            late_frames=self.frames.late,
            plant_restarts=self.frames.restarts,
            loop_breaks=self.loop_breaks,
            updates=core.controller.updates,
        )
        report = getattr(core.controller, "diagnostics_report", lambda: None)()
        if report is not None:
            summary["diagnostics"] = report["summary"]
        if cfg.summary_path:
            write_json(cfg.summary_path, summary)
        return summary

    def _loop(self, frames, commands, core: ControllerCore, desc: RigDescription) -> dict:
        cfg = self.config
        budget_ns = int(self.budget_us * 1000)
        k = desc.num_channels
        shape = desc.image_shape
        decode_frame = FrameDecoder()  # this receiver's: it remembers the layout of its plant's frames
        freerun = desc.timing_mode is TimingMode.FREERUN
        watchdog = threading.Thread(target=self._watchdog, name="controller-watchdog", daemon=True)
        watchdog.start()

        command = core.start()
        t_sent = time.perf_counter_ns()
        commands.put(encode_command(command))
        t_start = time.perf_counter()
        self._last_activity = last_frame_time = time.monotonic()
        end = time.monotonic() + cfg.duration_s if cfg.duration_s else float("inf")
        receive = cfg.wait.receiver(frames)
        while not self.stop_event.is_set() and (cfg.exchanges is None or core.stats.exchanges < cfg.exchanges):
            if time.monotonic() >= end:
                break
            sample = receive()
            t_recv = time.perf_counter_ns()
            if not self._requests.empty():
                self._serve_requests()  # first: a controller loaded now may read the pixels of this frame
            head, payload = frame_bytes(sample, core.controller.uses_image)
            t_copy = time.perf_counter_ns()
            if payload == self.wake_token or not self._plant_present.is_set():
                if self.stop_event.is_set():
                    break
                now = time.monotonic()
                if not self._plant_present.is_set():
                    self._break_loop("plant left the network")
                if cfg.give_up_s and now - last_frame_time > cfg.give_up_s:
                    raise NodeError(f"no frame from the plant of rig {self.rig_name!r} for {cfg.give_up_s:g} s")
                if now - self._last_activity > cfg.frame_timeout_s:
                    # Lost command or frame, or a restarted plant: resend. A plant answers a repeated
                    # seq with its last frame; a new plant takes it as its first command.
                    self._break_loop(f"no answer to command {core.command_seq} for {cfg.frame_timeout_s:g} s")
                    commands.put(encode_command(core.last_command))
                    self.resends += 1
                    self._last_activity = now
                if payload == self.wake_token:
                    continue
            skipped = 0
            if freerun:
                newer, skipped = newest_sample(frames, self.wake_token)
                if newer is not None:
                    head, payload = frame_bytes(newer, core.controller.uses_image)
                    core.stale_frames += skipped
                    t_copy = time.perf_counter_ns()
            try:
                if head is None:
                    frame = decode_frame(payload, channels=k, image_shape=shape)
                else:
                    frame = decode_frame_head(head, channels=k)
                    self.frames_from_head += 1
            except ProtocolError as exc:
                self.protocol_errors += 1
                self.errors.append(str(exc))
                continue
            last_frame_time = time.monotonic()
            self.frames.observe(frame.seq, frame.publish_time_ns, time.time_ns(), budget_ns, skipped)
            if not core.answers_last_command(frame):
                core.stale_frames += 1
                continue
            self._last_activity = last_frame_time
            self._restore_loop()
            rtt = t_recv - t_sent
            done = cfg.exchanges is not None and core.stats.exchanges + 1 >= cfg.exchanges
            t_parse = time.perf_counter_ns()
            command = core.on_frame(frame)
            t_step = time.perf_counter_ns()
            payload = encode_command(command)
            if core.controller.phase != self._phase:
                # A phase switch goes out at once, so a recording marks it to the exchange.
                self._phase = core.controller.phase
                self.publish_status()
            # The RTT runs from handing the command to Zenoh to having the answering frame's bytes,
            # like the raw ping-pong's; compute is frame in -> command encoded.
            t_sent = time.perf_counter_ns()
            if not done:
                commands.put(payload)
            if core.stats.exchanges > cfg.warmup_exchanges:
                core.stats.add_timing(rtt, t_sent - t_recv, budget_ns)
                self.stages.add((t_recv, t_copy, t_parse, t_step, t_sent, time.perf_counter_ns()))
            elif core.stats.exchanges == cfg.warmup_exchanges:
                t_start = time.perf_counter()
        wall = time.perf_counter() - t_start
        summary = core.stats.summary()
        summary["wall_s"] = wall
        summary["zenoh_threads"] = zenoh_threads()
        if self.stages.count:
            summary["stages_us"] = self.stages.summary()
        measured = core.stats.exchanges - min(cfg.warmup_exchanges, core.stats.exchanges)
        summary["exchanges_per_s"] = measured / wall if wall > 0 else 0.0
        if cfg.samples_path:
            write_json(cfg.samples_path, {"rtt_us": core.stats.recent_rtt_us()}, indent=None)
        return summary
