"""``powerbeam replay --controller``: re-run a controller open loop on a recording.

Open-loop re-evaluation feeds the recorded frames to a controller in process and compares the
commands it issues with the recorded ones; replaying a lockstep run with the controller and seed
that made it reproduces its commands exactly (the regression tool for controllers). It joins the
recorder's reading and the controller library, so it lives in the application layer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.core import ControllerCore
from controller.registry import build_controller
from protocol.codec import FrameDecoder, decode_command, decode_rig_description
from protocol.errors import ProtocolError
from recorder.reading import RecordingError, RecordingScan


def reevaluate(path: str | Path, controller: str, *, seed: int | None = None, overrides: dict | None = None) -> dict:
    """Feed the recorded frames to ``controller`` open loop and compare its commands with the recorded ones.

    Returns the number of commands compared, the maximum absolute difference per
    channel, mismatched kinds, and whether the commands were reproduced exactly.
    """
    scan = RecordingScan(path)
    run_seed = None
    description = None
    core: ControllerCore | None = None
    waiting: list[tuple[str, bytes]] = []  # frames and commands seen before the rig description (normally none)
    produced: dict[int, object] = {}
    decode_frame = FrameDecoder()
    recorded: dict[int, object] = {}

    def take(leaf: str, data: bytes) -> None:
        # Decoded with the rig's K and image shape: a truncated command is not a valid shorter one.
        k = description.num_channels
        if leaf == "frame":
            frame = decode_frame(data, channels=k, image_shape=description.image_shape)
            if frame.command_seq == core.command_seq:
                cmd = core.on_frame(frame, clock=lambda: 0)
                produced[cmd.seq] = cmd
        else:
            cmd = decode_command(data, channels=k)
            recorded[cmd.seq] = cmd

    for msg in scan.messages(["*/info", "*/frame", "*/command"]):
        leaf = msg.topic.rsplit("/", 1)[-1]
        try:
            if leaf == "info" and description is None:
                description = decode_rig_description(msg.data)
                if seed is None:
                    run_seed = int(scan.run_config().get("seed", description.seed))
                core = ControllerCore(build_controller(controller, description, overrides,
                                                       seed if seed is not None else run_seed), description)
                first = core.start(clock=lambda: 0)
                produced[first.seq] = first
                for early_leaf, data in waiting:
                    take(early_leaf, data)
                waiting.clear()
            elif leaf in ("frame", "command"):
                if description is None:
                    waiting.append((leaf, msg.data))
                else:
                    take(leaf, msg.data)
        except ProtocolError as exc:
            raise RecordingError(f"{path}: recorded {leaf} does not decode: {exc}") from None
    if description is None:
        raise RecordingError(f"{path}: no rig description in the recording (powerbeam/<rig>/info)")
    if not recorded:
        raise RecordingError(f"{path}: no commands recorded")
    seed = seed if seed is not None else run_seed
    k = description.num_channels
    max_diff = np.zeros(k)
    compared = kinds = 0
    for cmd in produced.values():
        ref = recorded.get(cmd.seq)
        if ref is None:
            continue
        compared += 1
        np.maximum(max_diff, np.abs(cmd.control - ref.control), out=max_diff)
        kinds += cmd.kind != ref.kind
    return {
        "controller": controller,
        "seed": seed,
        "commands_recorded": len(recorded),
        "commands_compared": compared,
        "kind_mismatches": kinds,
        "max_abs_diff": max_diff.tolist(),
        "max_abs_diff_all": float(max_diff.max()) if k else 0.0,
        "exact": bool(compared > 0 and kinds == 0 and not max_diff.any()),
        "channels": [c.name for c in description.channels],
    }
