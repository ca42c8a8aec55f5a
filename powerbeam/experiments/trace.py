"""The compact time series of a run that the figures and numbers are made from.

One entry per frame measured under APPLY (the controller's control state; SPGD and
training probes at t + 1/2 are left out, as in the run summary): simulated time, J,
the rig command u and the controller's phase. Also the last APPLY frame's PVA image
(figure 8 d, e) and the rig description (channel names, geometry for the Zernike
projection). Stored as ``trace.npz`` next to the run's MCAP recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.codec import decode_rig_description, encode_rig_description
from protocol.messages import Frame, RigDescription


@dataclass
class Trace:
    """APPLY-frame series of one run (arrays of equal length ``n``)."""

    time_s: np.ndarray
    metric: np.ndarray
    control: np.ndarray
    """(n, K) rig commands."""
    phase: np.ndarray
    """(n,) indices into ``phase_names``."""
    phase_names: list[str]
    image: np.ndarray
    """The PVA image of the last APPLY frame."""
    description: RigDescription

    def phase_mask(self, name: str) -> np.ndarray:
        """Frames measured in phase ``name`` (all False if the run never entered it)."""
        if name not in self.phase_names:
            return np.zeros(self.metric.shape, dtype=bool)
        return self.phase == self.phase_names.index(name)

    def window(self, start_s: float, stop_s: float) -> np.ndarray:
        """Frames with start_s <= t < stop_s."""
        return (self.time_s >= start_s) & (self.time_s < stop_s)

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.stem + ".partial.npz")
        np.savez_compressed(
            tmp,
            time_s=self.time_s,
            metric=self.metric,
            control=self.control,
            phase=self.phase,
            phase_names=np.array(self.phase_names),
            image=self.image,
            description=np.frombuffer(encode_rig_description(self.description), dtype=np.uint8),
        )
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> Trace:
        with np.load(path) as data:
            return cls(
                time_s=data["time_s"],
                metric=data["metric"],
                control=data["control"],
                phase=data["phase"],
                phase_names=[str(p) for p in data["phase_names"]],
                image=data["image"],
                description=decode_rig_description(data["description"].tobytes()),
            )


class TraceBuilder:
    """Fills preallocated arrays frame by frame (``steps`` APPLY frames expected)."""

    def __init__(self, description: RigDescription, steps: int) -> None:
        self.description = description
        k = description.num_channels
        self.time_s = np.zeros(steps)
        self.metric = np.zeros(steps, dtype=np.float32)
        self.control = np.zeros((steps, k), dtype=np.float32)
        self.phase = np.zeros(steps, dtype=np.uint8)
        self.phase_names: list[str] = []
        self.image: np.ndarray | None = None
        self.count = 0

    def add(self, frame: Frame, phase: str) -> None:
        """Append one APPLY frame measured in ``phase``."""
        i = self.count
        if i >= self.time_s.size:  # more APPLY frames than planned: grow (never expected with a RunSpec)
            grow = max(16, i // 2)
            self.time_s = np.concatenate((self.time_s, np.zeros(grow)))
            self.metric = np.concatenate((self.metric, np.zeros(grow, dtype=np.float32)))
            self.control = np.concatenate((self.control, np.zeros((grow, self.control.shape[1]), np.float32)))
            self.phase = np.concatenate((self.phase, np.zeros(grow, dtype=np.uint8)))
        if phase not in self.phase_names:
            self.phase_names.append(phase)
        self.time_s[i] = frame.sim_time_s
        self.metric[i] = frame.metric
        self.control[i] = frame.control
        self.phase[i] = self.phase_names.index(phase)
        self.image = frame.image
        self.count += 1

    def build(self) -> Trace:
        n = self.count
        image = np.array(self.image, dtype=np.float32) if self.image is not None else np.zeros((1, 1), np.float32)
        return Trace(self.time_s[:n].copy(), self.metric[:n].copy(), self.control[:n].copy(), self.phase[:n].copy(),
                     list(self.phase_names), image, self.description)
