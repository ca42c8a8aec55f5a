"""The plant service: a thin Zenoh shell around a :class:`~plant.rig.Rig`.

It answers the rig description on ``powerbeam/<rig>/info``, receives commands on
``powerbeam/<rig>/command`` and publishes frames on ``powerbeam/<rig>/frame``
(docs/protocol.md). It does not know whether the rig is emulated or hardware.

Lockstep: one frame per accepted command. Free-run: frames at a fixed rate with
the latest accepted command (the rig's safe command until the first one).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from plant.core import PlantCore
from plant.rig import Rig
from protocol import keys
from protocol.codec import decode_command, encode_frame, encode_rig_description
from protocol.errors import ProtocolError
from protocol.messages import CommandKind, FrameFlag, RigDescription, TimingMode
from protocol.node import Node
from protocol.session import FRAME_QOS, INFO_ENCODING, TransportConfig


@dataclass(frozen=True)
class PlantServiceConfig:
    rig: str = keys.DEFAULT_RIG
    node: str = "plant"
    mode: TimingMode = TimingMode.LOCKSTEP
    frame_rate_hz: float = 1000.0
    """Free-run frame rate (wall clock); simulated time still advances one time step per frame."""
    status_period_s: float = 1.0
    budget_us: float = 500.0
    """Free-run: a frame counts as answered in time if a command answering it arrives within this budget."""
    summary_path: str | None = None
    transport: TransportConfig = dataclasses.field(default_factory=TransportConfig)


class PlantService(Node):
    """Runs a rig behind the protocol until stopped."""

    def __init__(self, rig: Rig, config: PlantServiceConfig) -> None:
        super().__init__(config.rig, config.node, "plant", config.transport, config.status_period_s)
        self.config = config
        self.rig = rig
        self.core: PlantCore | None = None
        self.description: RigDescription | None = None
        self.frames_published = 0
        self._rate_mark = (time.monotonic(), 0)
        self.command_age_us: list[float] = []
        self.command_age_frames: list[int] = []
        self._publish_times: dict[int, int] = {}
        self.answered_in_budget = 0

    # --- status ------------------------------------------------------------------------

    def status_snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        counters: dict[str, int] = {"frames_published": self.frames_published}
        gauges: dict[str, float] = {}
        if self.core is not None:
            counters.update(self.core.guard.counters.as_dict())
            counters["commands_duplicate"] = self.core.duplicates
            counters["commands_stale"] = self.core.stale
        now = time.monotonic()
        t0, n0 = self._rate_mark
        if now > t0:
            gauges["frame_rate_hz"] = (self.frames_published - n0) / (now - t0)
        self._rate_mark = (now, self.frames_published)
        return counters, gauges

    # --- main loop -----------------------------------------------------------------------

    def run(self) -> None:
        """Configure and activate the rig, serve until a stop is requested, then shut everything down."""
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
        info_payload = encode_rig_description(desc)
        session = self.open()
        try:
            self._frames = session.declare_publisher(keys.frame(self.rig_name), **FRAME_QOS)
            self._commands = session.declare_subscriber(keys.command(self.rig_name), zenoh.handlers.FifoChannel(1024))
            self.wake_on_stop(keys.command(self.rig_name))

            def answer_info(query: zenoh.Query) -> None:
                query.reply(keys.info(self.rig_name), info_payload, encoding=INFO_ENCODING)

            self._info = session.declare_queryable(keys.info(self.rig_name), answer_info)
            self.state = "waiting" if self.config.mode is TimingMode.LOCKSTEP else "running"
            self.announce()
            if self.config.mode is TimingMode.LOCKSTEP:
                self._run_lockstep()
            else:
                self._run_freerun()
        finally:
            self.state = "stopped"
            self.rig.shutdown()
            self.close()
            if self.config.summary_path:
                Path(self.config.summary_path).write_text(json.dumps(self.summary(), indent=2))

    def summary(self) -> dict:
        """Counters, and in free-run the command age at application and the fraction answered in time."""
        counters, _ = self.status_snapshot()
        out: dict = {"counters": counters, "mode": self.config.mode.value, "frames": self.frames_published}
        if self.command_age_us:
            ages = np.asarray(self.command_age_us)
            frames = np.asarray(self.command_age_frames)
            out.update(
                command_age_p50_us=float(np.percentile(ages, 50)), command_age_p99_us=float(np.percentile(ages, 99)),
                command_age_mean_frames=float(frames.mean()), command_age_max_frames=int(frames.max()),
                commands_applied=int(ages.size),
                answered_in_budget_fraction=self.answered_in_budget / max(self.frames_published, 1),
                budget_us=self.config.budget_us,
            )
        return out

    def _decode(self, payload: bytes):
        try:
            return decode_command(payload, channels=self.core.num_channels)
        except ProtocolError as exc:
            self.core.guard.counters.reject(exc.reason)
            self.errors.append(str(exc))
            return None

    def _publish(self, frame) -> None:
        self._frames.put(encode_frame(frame))
        self.frames_published += 1
        if self.config.mode is TimingMode.FREERUN:
            self._publish_times[frame.seq] = frame.publish_time_ns
            self._publish_times.pop(frame.seq - 4096, None)

    def _run_lockstep(self) -> None:
        core = self.core
        while not self.stop_event.is_set():
            sample = self._commands.recv()
            payload = sample.payload.to_bytes()
            if payload == self.wake_token:
                continue
            command = self._decode(payload)
            if command is None:
                continue
            self.state = "running"
            frame = core.handle(command)
            if frame is not None:
                self._publish(frame)

    def _account_age(self, command) -> None:
        now = time.time_ns()
        self.command_age_us.append((now - command.publish_time_ns) / 1e3)
        self.command_age_frames.append(self.core.frame_seq - command.frame_seq)
        # In time = the controller published its answer within the budget after the frame was
        # published (frame transport + controller compute; same-host clocks, or synchronized ones).
        published = self._publish_times.pop(command.frame_seq, None)
        if published is not None and (command.publish_time_ns - published) / 1e3 <= self.config.budget_us:
            self.answered_in_budget += 1

    def _run_freerun(self) -> None:
        core = self.core
        period = 1.0 / self.config.frame_rate_hz
        control = self.description.safe_command
        fresh_flags = 0
        next_tick = time.perf_counter()
        while not self.stop_event.is_set():
            fresh = False
            while (sample := self._commands.try_recv()) is not None:
                payload = sample.payload.to_bytes()
                if payload == self.wake_token:
                    continue
                command = self._decode(payload)
                if command is None:
                    continue
                if command.seq == 1 and command.frame_seq == 0:
                    core.last_command_seq = 0  # a new controller's numbering
                if command.seq <= core.last_command_seq:
                    continue
                control, fresh_flags = core.guard.admit(command.control)
                if command.kind is CommandKind.MEASURE:
                    fresh_flags |= FrameFlag.PROBE
                core.last_command_seq = command.seq
                fresh = True
                self._account_age(command)
            flags = fresh_flags if fresh else fresh_flags | FrameFlag.HELD
            self._publish(core.hold(control, flags))
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                self.stop_event.wait(delay)
            else:
                next_tick = time.perf_counter()  # late: do not try to catch up with a burst
