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
    centroid: np.ndarray | None = None
    """(n, 2) intensity centroid (x = columns, y = rows) of each frame's PVA image, in pixels from the image's
    centre (NaN for a dark frame); None in traces written before it was kept."""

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
            **({} if self.centroid is None else {"centroid": self.centroid}),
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
                centroid=data["centroid"] if "centroid" in data else None,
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
        self.centroid = np.zeros((steps, 2), dtype=np.float32)
        self._grid: tuple[np.ndarray, np.ndarray] | None = None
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
            self.centroid = np.concatenate((self.centroid, np.zeros((grow, 2), np.float32)))
        if phase not in self.phase_names:
            self.phase_names.append(phase)
        self.time_s[i] = frame.sim_time_s
        self.metric[i] = frame.metric
        self.control[i] = frame.control
        self.phase[i] = self.phase_names.index(phase)
        self.image = frame.image
        self.centroid[i] = self._centroid(frame.image)
        self.count += 1

    def _centroid(self, image: np.ndarray | None) -> tuple[float, float]:
        """Intensity centroid in pixels from the image's centre (the spot-jitter diagnostic)."""
        if image is None or image.ndim != 2:
            return (np.nan, np.nan)
        if self._grid is None or self._grid[0].size != image.shape[1] or self._grid[1].size != image.shape[0]:
            self._grid = (np.arange(image.shape[1]) - (image.shape[1] - 1) / 2,
                          np.arange(image.shape[0]) - (image.shape[0] - 1) / 2)
        total = float(image.sum(dtype=np.float64))
        if not total > 0:
            return (np.nan, np.nan)
        columns, rows = self._grid
        return (float(image.sum(axis=0, dtype=np.float64) @ columns) / total,
                float(image.sum(axis=1, dtype=np.float64) @ rows) / total)

    def build(self) -> Trace:
        n = self.count
        image = np.array(self.image, dtype=np.float32) if self.image is not None else np.zeros((1, 1), np.float32)
        return Trace(self.time_s[:n].copy(), self.metric[:n].copy(), self.control[:n].copy(), self.phase[:n].copy(),
                     list(self.phase_names), image, self.description, self.centroid[:n].copy())
