"""The plant service: a thin Zenoh shell around a :class:`~plant.rig.Rig`.

It answers the rig description on ``powerbeam/<rig>/info``, receives commands on
``powerbeam/<rig>/command`` and publishes frames on ``powerbeam/<rig>/frame``, each
with its head as the sample's attachment (docs/protocol.md). It does not know whether
the rig is emulated or hardware.

Lockstep: one frame per accepted command. Free-run: frames at a fixed rate with
the latest accepted command (the rig's safe command until the first one).
"""

from __future__ import annotations

import dataclasses
import enum
import time
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from plant.core import CommandVerdict, PlantCore
from plant.rig import Rig
from plant.scenarios import Scenario
from protocol import keys
from protocol.codec import decode_command, encode_frame_parts, encode_rig_description
from protocol.errors import ProtocolError
from protocol.files import write_json
from protocol.latency import LatencyHistogram, StageClock
from protocol.messages import CommandKind, FrameFlag, RigDescription, TimingMode
from protocol.node import Node, NodeState, RateMeter
from protocol.session import FRAME_QOS, INFO_ENCODING, TransportConfig, WaitConfig, zenoh_threads

PLANT_STAGES = ("copy", "decode", "compute", "encode", "put")
"""A lockstep plant exchange: command bytes out of the sample, decode and checks, the rig (apply + read),
frame encode, Zenoh put."""


class SafeAction(enum.StrEnum):
    """What the plant's safe state applies."""

    SAFE = "safe"
    """The rig's safe command (for hardware: laser disabled)."""
    HOLD = "hold"
    """Keep the last valid command."""


class PlantServiceConfig(BaseModel):
    """How the plant service runs a rig (frozen; ``powerbeam plant --config`` reads it as JSON)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rig: str = keys.DEFAULT_RIG
    """The rig's name: its keys are ``powerbeam/<rig>/...``."""
    node: str = "plant"
    """Node name (liveliness and status keys)."""
    mode: TimingMode = TimingMode.LOCKSTEP
    """``lockstep``: one frame per accepted command; ``freerun``: frames at ``frame_rate_hz``."""
    frame_rate_hz: float = Field(1000.0, gt=0)
    """Free-run frame rate (wall clock); simulated time still advances one time step per frame."""
    status_period_s: float = Field(1.0, gt=0)
    """Seconds between status messages."""
    budget_us: float = Field(500.0, gt=0)
    """Free-run: a frame counts as answered in time if a command answering it arrives within this budget."""
    watchdog_s: float | None = Field(None, gt=0)
    """Free-run: enter the safe state when no valid command arrived for this long (default: 5 frame periods,
    at least 20 ms).
    Lockstep: after this long without a command the plant reports ``waiting`` (default 1 s)."""
    safe_action: SafeAction = SafeAction.SAFE
    """What the safe state applies."""
    summary_path: str | None = None
    """Write the plant's summary (counters, free-run command age) here as JSON on exit."""
    transport: TransportConfig = Field(default_factory=TransportConfig)
    """Zenoh endpoints and mode."""
    wait: WaitConfig = Field(default_factory=WaitConfig)
    """How the lockstep loop waits for commands (block, or spin first; CPU affinity)."""


class PlantService(Node):
    """Runs a rig behind the protocol until stopped."""

    def __init__(self, rig: Rig, config: PlantServiceConfig) -> None:
        super().__init__(config.rig, config.node, "plant", config.transport, config.status_period_s)
        self.config = config
        self.rig = rig
        self.core: PlantCore | None = None
        self.description: RigDescription | None = None
        self.frames_published = 0
        self._latest: tuple[bytes, bytes] | None = None
        """The latest frame published (payload, head): what a latest-frame query is answered with."""
        self.frame_rate = RateMeter()
        self.command_age = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.stages = StageClock(PLANT_STAGES)
        """Lockstep: where a plant's exchange goes (docs/benchmarks.md, "Where the time goes")."""
        """Lockstep: command bytes received -> frame handed to Zenoh (decode, guard, apply, measure, encode)."""
        self.command_age_frames_total = 0
        self.command_age_frames_max = 0
        self._publish_times: dict[int, int] = {}
        self.answered_in_budget = 0
        self.watchdog_trips = 0
        self.last_trip_delay_s: float | None = None
        self._last_command_time = time.monotonic()
        self._got_command = False
        if config.watchdog_s is not None:
            self.watchdog_s = config.watchdog_s
        else:
            # A few frame periods, but not less than 20 ms: a controller on a busy general-purpose
            # host stalls for milliseconds now and then, and each stall would drop the loop to safe.
            self.watchdog_s = max(5.0 / config.frame_rate_hz, 0.02) if config.mode is TimingMode.FREERUN else 1.0

    @property
    def state(self) -> NodeState:
        """running / waiting / safe / fault / stopped (lockstep: waiting when no command came lately)."""
        if (self._state is NodeState.RUNNING and self.config.mode is TimingMode.LOCKSTEP
                and time.monotonic() - self._last_command_time > self.watchdog_s):
            return NodeState.WAITING
        return self._state

    @state.setter
    def state(self, value: NodeState) -> None:
        self._state = value

    # --- status ------------------------------------------------------------------------

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        counters: dict[str, int] = {"frames_published": self.frames_published}
        gauges: dict[str, float] = {}
        if self.core is not None:
            counters.update(self.core.guard.counters.as_dict())
            counters["commands_duplicate"] = self.core.duplicates
            counters["commands_stale"] = self.core.stale
            counters["watchdog_trips"] = self.watchdog_trips
            counters.update(self.rig.counters())
        gauges["frame_rate_hz"] = self.frame_rate.rate
        return counters, gauges

    def update_rates(self) -> None:
        self.frame_rate.update(self.frames_published)

    # --- main loop -----------------------------------------------------------------------

    def run(self) -> None:
        """Configure and activate the rig, serve until a stop is requested, then shut everything down."""
        self.config.wait.apply_affinity()
        self.rig.configure()
        self.rig.activate()
        desc = dataclasses.replace(
            self.rig.describe(),
            rig=self.rig_name,
            timing_mode=self.config.mode,
            frame_period_s=(1.0 / self.config.frame_rate_hz) if self.config.mode is TimingMode.FREERUN else 0.0,
        )
        self.description = desc
        self.core = PlantCore(self.rig)
        session = self.open()
        try:
            self._frames = self.declare(session.declare_publisher(keys.frame(self.rig_name), **FRAME_QOS))
            self._commands = self.declare(
                session.declare_subscriber(keys.command(self.rig_name), zenoh.handlers.FifoChannel(1024)))
            self.wake_on_stop(keys.command(self.rig_name))

            def answer_info(query: zenoh.Query) -> None:
                payload = encode_rig_description(dataclasses.replace(desc, state=self.state))
                query.reply(keys.info(self.rig_name), payload, encoding=INFO_ENCODING)

            self.declare(session.declare_queryable(keys.info(self.rig_name), answer_info))
            self.declare(session.declare_queryable(keys.latest_frame(self.rig_name), self._answer_latest))
            self.state = NodeState.WAITING
            self._last_command_time = time.monotonic() - self.watchdog_s
            self.announce()
            if self.config.mode is TimingMode.LOCKSTEP:
                self._run_lockstep()
            else:
                self._run_freerun()
        finally:
            self.state = NodeState.STOPPED
            self.rig.shutdown()
            self.close()
            if self.config.summary_path:
                write_json(self.config.summary_path, self.summary())

    def summary(self) -> dict:
        """Counters, and in free-run the command age at application and the fraction answered in time."""
        counters, _ = self.status_snapshot()
        out: dict = {"counters": counters, "mode": self.config.mode.value, "frames": self.frames_published,
                     "zenoh_threads": zenoh_threads()}
        if self.compute.count:
            out.update({k.replace("compute", "plant_compute"): v for k, v in self.compute.summary("compute").items()})
        if self.stages.count:
            out["stages_us"] = self.stages.summary()
        if self.command_age.count:
            ages = self.command_age
            out.update(
                command_age_p50_us=ages.percentile(50) / 1e3, command_age_p99_us=ages.percentile(99) / 1e3,
                command_age_mean_frames=self.command_age_frames_total / ages.count,
                command_age_max_frames=self.command_age_frames_max, commands_applied=ages.count,
                answered_in_budget_fraction=self.answered_in_budget / max(self.frames_published, 1),
                budget_us=self.config.budget_us,
            )
        return out

    def _answer_latest(self, query: zenoh.Query) -> None:
        """The latest frame as published (payload, head as attachment), for a viewer polling at its own rate
        (powerbeam view); no reply before the first frame."""
        latest = self._latest
        if latest is None:
            return
        try:
            query.reply(keys.latest_frame(self.rig_name), latest[0], encoding=FRAME_QOS["encoding"],
                        attachment=latest[1])
        except Exception as exc:  # a reply to a vanished querier is not our failure
            self.errors.append(f"latest frame query: {exc}")

    def _decode(self, payload: bytes):
        try:
            return decode_command(payload, channels=self.core.num_channels)
        except ProtocolError as exc:
            self.core.guard.counters.reject(exc.reason)
            self.errors.append(str(exc))
            return None

    def _publish(self, frame) -> None:
        self._put(frame, *encode_frame_parts(frame))

    def _put(self, frame, payload: bytes, head: bytes) -> None:
        # The head rides along as the attachment: a controller that reads no pixels (SPGD) takes it instead
        # of copying the payload out of Zenoh (docs/protocol.md, section 3.1).
        self._frames.put(payload, attachment=head)
        self._latest = (payload, head)
        self.frames_published += 1
        if self.config.mode is TimingMode.FREERUN:
            self._publish_times[frame.seq] = frame.publish_time_ns
            self._publish_times.pop(frame.seq - 4096, None)

    def _run_lockstep(self) -> None:
        core = self.core
        clock = time.perf_counter_ns
        receive = self.config.wait.receiver(self._commands)
        while not self.stop_event.is_set():
            sample = receive()
            t_recv = clock()
            payload = sample.payload.to_bytes()
            if payload == self.wake_token:
                continue
            t_copy = clock()
            command = self._decode(payload)
            if command is None:
                continue
            t_decode = clock()
            self.state = NodeState.RUNNING
            self._last_command_time = time.monotonic()
            frame = core.handle(command)
            if frame is not None:
                t_compute = clock()
                payload, head = encode_frame_parts(frame)
                t_encode = clock()
                self.compute.add(t_encode - t_recv)
                self._put(frame, payload, head)
                self.stages.add((t_recv, t_copy, t_decode, t_compute, t_encode, clock()))

    def _account_age(self, command) -> None:
        now = time.time_ns()
        self.command_age.add(max(now - command.publish_time_ns, 0))
        frames = self.core.frame_seq - command.frame_seq
        self.command_age_frames_total += frames
        self.command_age_frames_max = max(self.command_age_frames_max, frames)
        # In time = the controller published its answer within the budget after the frame was
        # published (frame transport + controller compute; same-host clocks, or synchronized ones).
        published = self._publish_times.pop(command.frame_seq, None)
        if published is not None and (command.publish_time_ns - published) / 1e3 <= self.config.budget_us:
            self.answered_in_budget += 1

    def _latest_command(self):
        """Drain the command queue; the newest valid command of the current stream, or None."""
        core = self.core
        latest = None
        while (sample := self._commands.try_recv()) is not None:
            payload = sample.payload.to_bytes()
            if payload == self.wake_token:
                continue
            command = self._decode(payload)
            if command is None or core.classify(command) is not CommandVerdict.FRESH:
                continue
            core.last_command_seq = command.seq
            latest = command
        return latest

    def _run_freerun(self) -> None:
        """Fixed-rate frames with the latest valid command; the watchdog enters the safe state.

        Until the first command, and whenever no valid command came for ``watchdog_s``,
        the plant is in its safe state: it applies the rig's safe command (or holds the
        last one) and flags every frame SAFE_STATE, until a valid new command arrives.
        """
        core = self.core
        period = 1.0 / self.config.frame_rate_hz
        safe = self.description.safe_command
        control = safe
        flags = 0
        next_tick = time.perf_counter()
        while not self.stop_event.is_set():
            command = self._latest_command()
            now = time.monotonic()
            if command is not None:
                control, flags = core.guard.admit(command.control)
                if command.kind is CommandKind.MEASURE:
                    flags |= FrameFlag.PROBE
                self._account_age(command)
                self._last_command_time = now
                self._got_command = True
                self.state = NodeState.RUNNING
                frame_flags = flags
            elif self._state is NodeState.RUNNING and now - self._last_command_time > self.watchdog_s:
                self.watchdog_trips += 1
                self.last_trip_delay_s = now - self._last_command_time
                self.state = NodeState.SAFE
                self.errors.append(f"watchdog: no valid command for {self.last_trip_delay_s * 1e3:.1f} ms")
                frame_flags = flags | FrameFlag.HELD
            else:
                frame_flags = flags | FrameFlag.HELD
            if self._state in (NodeState.SAFE, NodeState.WAITING):
                applied = safe if (self.config.safe_action is SafeAction.SAFE or not self._got_command) else control
                frame_flags = (frame_flags & ~FrameFlag.PROBE) | FrameFlag.SAFE_STATE
                core.guard.settle(applied)
            else:
                applied = control
            self._publish(core.hold(applied, frame_flags))
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                self.stop_event.wait(delay)
            else:
                next_tick = time.perf_counter()  # late: do not try to catch up with a burst


class PlantConfig(BaseModel):
    """What ``powerbeam plant --config`` runs: a rig (an emulated scenario or a driver) and its service."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: Scenario = Scenario.TRACKING
    """The emulated rig (plant.scenarios.SCENARIOS); ignored with a ``driver``."""
    preset: str | None = None
    """The scenario's preset (beam: ``fast`` | ``paper``)."""
    seed: int = Field(0, ge=0)
    """Seed of the emulated rig (turbulence screens, trajectory)."""
    settings: dict[str, Any] = Field(default_factory=dict)
    """Scenario settings over the preset (plant.beam.BeamConfig / plant.tracking.TrackingConfig fields), or
    the driver's constructor keywords."""
    driver: str | None = None
    """``module:Class`` of a hardware driver (a plant.rig.Rig subclass) instead of the scenario."""
    service: PlantServiceConfig = Field(default_factory=PlantServiceConfig)
    """How the plant service runs the rig (rig name, timing mode, watchdog, transport)."""

    def build_rig(self) -> Rig:
        """The (unconfigured) rig; ScenarioError / RigError (one line) on bad settings."""
        if self.driver:
            from plant.drivers import load_driver

            return load_driver(self.driver, rig_name=self.service.rig, settings=dict(self.settings))
        from plant.scenarios import make_rig

        return make_rig(self.scenario.value, preset=self.preset, overrides=dict(self.settings),
                        rig_name=self.service.rig, seed=self.seed)
