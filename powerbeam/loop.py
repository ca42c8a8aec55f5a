"""The closed loop in one process: plant and controller objects stepped directly, no Zenoh.

Used by tests and fast experiments. It drives the same :class:`~plant.core.PlantCore`
and :class:`~controller.core.ControllerCore` as the services, so with the same seed
it produces exactly the frame stream of a lockstep two-process run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from controller.base import Controller
from controller.core import ControllerCore
from plant.core import PlantCore
from plant.rig import Rig
from protocol.messages import Command, Frame


@dataclass
class LoopResult:
    summary: dict
    frames: list[Frame]
    commands: list[Command]


def run_inprocess(
    rig: Rig,
    controller: Controller,
    exchanges: int,
    *,
    keep_frames: bool = False,
    on_frame: Callable[[Frame, Command], None] | None = None,
) -> LoopResult:
    """Run ``exchanges`` command/frame exchanges in lockstep and return the run summary.

    ``keep_frames`` keeps every frame and command (memory: one image per frame);
    ``on_frame`` is called after each exchange (progress, recording).
    """
    if exchanges < 1:
        raise ValueError(f"exchanges must be >= 1, got {exchanges}")
    with rig:
        plant = PlantCore(rig)
        core = ControllerCore(controller, plant.description)
        frames: list[Frame] = []
        commands: list[Command] = []
        command = core.start()
        t0 = time.perf_counter()
        for _ in range(exchanges):
            frame = plant.handle(command)
            if keep_frames:
                frames.append(frame)
                commands.append(command)
            c0 = time.perf_counter_ns()
            command = core.on_frame(frame)
            core.stats.add_timing(None, time.perf_counter_ns() - c0, 1 << 62)
            if on_frame is not None:
                on_frame(frame, command)
        wall = time.perf_counter() - t0
    summary = core.stats.summary()
    summary["wall_s"] = wall
    summary["exchanges_per_s"] = exchanges / wall if wall > 0 else float("inf")
    summary["updates"] = controller.updates
    return LoopResult(summary, frames, commands)
