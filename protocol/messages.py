"""The protocol's messages as plain Python objects (docs/protocol.md).

These are what the core and the services exchange; :mod:`protocol.codec`
turns them into the protobuf wire format of ``powerbeam.proto`` and back.
Control vectors are float64 numpy arrays, images float32 arrays of shape
(height, width), times in seconds (simulated) or integer nanoseconds (wall).
"""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass, field

import numpy as np

PROTOCOL_VERSION = 1
"""Major protocol version carried in every message; decoders reject any other."""

IMAGE_ENCODING = "32FC1"
"""The only pixel encoding of v1: one float32 channel, little-endian."""


class CommandKind(enum.IntEnum):
    """What a command asks of a lockstep plant (docs/protocol.md, "Timing modes")."""

    APPLY = 0
    """The controller's new control state: advance to the next time step and measure."""
    MEASURE = 1
    """A probe (SPGD's u_t + du_t): measure half a step later without advancing."""


class TimingMode(enum.StrEnum):
    """How the plant paces frames."""

    LOCKSTEP = "lockstep"
    FREERUN = "freerun"


class FrameFlag(enum.IntFlag):
    """Bits of ``Frame.flags``."""

    NONE = 0
    CLAMPED = 1
    """At least one channel of the command was clamped to the actuator limits."""
    SAFE_STATE = 2
    """The plant is in its safe state: the applied control is not the controller's."""
    PROBE = 4
    """Measured under a MEASURE command (a perturbation probe)."""
    HELD = 8
    """Free-run: no new command since the previous frame; the last one was held."""
    SLEW_LIMITED = 16
    """At least one channel was slowed down by the slew-rate limit."""


KNOWN_FRAME_FLAGS = int(
    FrameFlag.CLAMPED | FrameFlag.SAFE_STATE | FrameFlag.PROBE | FrameFlag.HELD | FrameFlag.SLEW_LIMITED
)
KNOWN_COMMAND_FLAGS = 0
"""v1 defines no command flags; a receiver rejects any set bit (it might change the meaning)."""


@dataclass(frozen=True)
class Command:
    """One actuator command, controller -> plant."""

    seq: int
    frame_seq: int
    control: np.ndarray
    kind: CommandKind = CommandKind.APPLY
    publish_time_ns: int = 0
    flags: int = 0
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class Frame:
    """One sensor frame, plant -> controller. ``image`` is None (and ``pixel_pitch_m`` 0.0) for a frame read
    from its head, without its pixels (``protocol.codec.decode_frame_head``)."""

    seq: int
    command_seq: int
    sim_time_s: float
    metric: float
    image: np.ndarray | None
    control: np.ndarray
    pixel_pitch_m: float
    publish_time_ns: int = 0
    flags: int = 0
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class ChannelSpec:
    """One actuator channel: name, unit, limits, safe value, slew limit (0 = none)."""

    name: str
    unit: str
    min: float
    max: float
    safe: float = 0.0
    max_slew: float = 0.0


@dataclass(frozen=True)
class ImageSpec:
    """Shape and sampling of the sensor image."""

    width: int
    height: int
    pixel_pitch_m: float
    origin_x_m: float
    origin_y_m: float
    encoding: str = IMAGE_ENCODING


@dataclass(frozen=True)
class Geometry:
    """Transmitter geometry (fiber array); empty for rigs without one."""

    subaperture_x_m: tuple[float, ...] = ()
    subaperture_y_m: tuple[float, ...] = ()
    subaperture_diameter_m: float = 0.0
    beamlet_radius_m: float = 0.0
    wavelength_m: float = 0.0
    distance_m: float = 0.0
    controls_per_subaperture: int = 0
    aperture_diameter_m: float = 0.0


@dataclass(frozen=True)
class RigDescription:
    """What a plant says about itself on ``powerbeam/<rig>/info``."""

    rig: str
    scenario: str
    channels: tuple[ChannelSpec, ...]
    image: ImageSpec
    time_step_s: float
    timing_mode: TimingMode
    frame_period_s: float = 0.0
    geometry: Geometry = field(default_factory=Geometry)
    metric: str = ""
    config_json: str = "{}"
    software: str = ""
    state: str = "running"
    seed: int = 0
    version: int = PROTOCOL_VERSION

    @property
    def num_channels(self) -> int:
        """K, the length of every control vector."""
        return len(self.channels)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of every frame's image: what ``decode_frame(image_shape=...)`` checks."""
        return (self.image.height, self.image.width)

    @property
    def lower_limits(self) -> np.ndarray:
        return np.array([c.min for c in self.channels], dtype=np.float64)

    @property
    def upper_limits(self) -> np.ndarray:
        return np.array([c.max for c in self.channels], dtype=np.float64)

    @property
    def safe_command(self) -> np.ndarray:
        return np.array([c.safe for c in self.channels], dtype=np.float64)

    @property
    def config(self) -> dict:
        """The scenario configuration the plant runs, decoded from ``config_json``."""
        return json.loads(self.config_json or "{}")


@dataclass(frozen=True)
class Status:
    """Periodic status of one node on ``powerbeam/<rig>/status/<node>``."""

    node: str
    role: str
    state: str
    publish_time_ns: int = 0
    counters: dict[str, int] = field(default_factory=dict)
    gauges: dict[str, float] = field(default_factory=dict)
    errors: tuple[str, ...] = ()
    seq: int = 0
    phase: str = ""
    """A controller's current phase (``run``, ``train``, ``inference``, ``iterate``, ``hold``); empty for others."""
    version: int = PROTOCOL_VERSION


CONTROL_ACTIONS = ("status", "train", "save", "load")


@dataclass(frozen=True)
class ControlRequest:
    """A runtime request to a controller (docs/protocol.md, "Control")."""

    action: str
    training: bool = False
    path: str = ""
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class ControlReply:
    """A controller's answer to a :class:`ControlRequest`."""

    ok: bool
    message: str = ""
    controller: str = ""
    phase: str = ""
    training: bool = False
    values: dict[str, float] = field(default_factory=dict)
    version: int = PROTOCOL_VERSION
