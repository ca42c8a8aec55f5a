"""The MCAP recording of one in-process experiment run, in the layout of ``powerbeam record``.

Channels (docs/api.md, "Recording layout"): ``powerbeam/<rig>/info`` (the rig
description, once), ``/frame`` and ``/command`` (the protobuf bytes the services
would have sent), ``/phase`` (JSON ``{sim_time_s, phase}`` at every switch of the
controller's phase, which ``powerbeam report`` draws as the training/inference
mark), and the recorder's PVA previews. Metadata: ``software``, ``run_config`` (the RunConfig that re-runs
the run over Zenoh, the shape every ``powerbeam run`` recording has), ``experiment`` (the run's spec, resolved
controller settings, device and threads), ``rig_description``, and ``recorder_summary`` at close.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from protocol import keys
from protocol.codec import encode_command, encode_frame, encode_rig_description
from protocol.messages import Command, Frame, RigDescription
from recorder.channels import RIG_DESCRIPTION, ChannelKind
from recorder.writer import RecordingWriter, WriterConfig, metadata_strings, software_versions

PHASE = ChannelKind(
    "powerbeam.PhaseChange",
    "json",
    "jsonschema",
    json.dumps(
        {
            "title": "powerbeam.PhaseChange",
            "description": "The controller's phase (train, inference, iterate, hold, run) from this simulated time on",
            "type": "object",
            "properties": {
                "sim_time_s": {"type": "number"},
                "phase": {"type": "string"},
                "frame_seq": {"type": "integer"},
            },
            "required": ["sim_time_s", "phase"],
        }
    ).encode(),
)


class RunRecording:
    """Writes one run's frames, commands, rig description and phase switches to ``path``."""

    def __init__(self, path: Path, description: RigDescription, run_config: dict, experiment: dict) -> None:
        from recorder.service import describe_for_metadata

        self.rig = description.rig
        self.frame_topic = keys.frame(self.rig)
        self.command_topic = keys.command(self.rig)
        self.phase_topic = f"{keys.prefix(self.rig)}/phase"
        metadata = {
            "software": software_versions(),
            # The same shape as a `powerbeam run` recording's (its RunConfig), so every reader reads both alike;
            # what only an experiment run has (its spec, resolved settings, device) goes beside it.
            "run_config": metadata_strings(run_config),
            "experiment": metadata_strings(experiment),
            "rig_description": describe_for_metadata(description),
        }
        # Block, never drop: an experiment's recording must be complete (the loop waits for the disk instead).
        self.writer = RecordingWriter(path, WriterConfig(compression="zstd", overload="block",
                                                          block_timeout_s=60.0), metadata)
        self.writer.submit(keys.info(self.rig), encode_rig_description(description), time.time_ns(), RIG_DESCRIPTION)

    def command(self, command: Command) -> None:
        self.writer.submit(self.command_topic, encode_command(command), time.time_ns())

    def frame(self, frame: Frame) -> None:
        self.writer.submit(self.frame_topic, encode_frame(frame), time.time_ns())

    def phase(self, sim_time_s: float, phase: str, frame_seq: int) -> None:
        data = json.dumps({"sim_time_s": sim_time_s, "phase": phase, "frame_seq": frame_seq}).encode()
        self.writer.submit(self.phase_topic, data, time.time_ns(), PHASE)

    def close(self) -> dict:
        """Finish the file; the recorder's summary (files, message counts, drops)."""
        return self.writer.close()
