"""Timing of the AI controller's network work per topology preset and device (sections 2.2, 2.3).

- inference step: one control step of the N_ws = 1 replica, image copy and normalization
  included (what a controller adds per APPLY command);
- training update: one weight update over a full N_ws-step window (re-run of the
  training replica, the single backward pass, the optimizer step).

``powerbeam bench controller`` runs it (K = 57, 256 x 256 by default; ``--k``, ``--image``, ``--preset``,
``--threads``, ``--device``).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from controller.ai.config import AIConfig
from controller.ai.controller import AIController
from protocol.messages import ChannelSpec, ImageSpec, RigDescription, TimingMode


def bench_description(k: int, image: tuple[int, int]) -> RigDescription:
    """A K-channel rig description with an image of the given (height, width), no geometry."""
    height, width = image
    return RigDescription(
        rig="bench",
        scenario="bench",
        channels=tuple(ChannelSpec(f"c{i:02d}", "1", -1.0, 1.0) for i in range(k)),
        image=ImageSpec(width, height, 1.0, 0.0, 0.0),
        time_step_s=1e-3,
        timing_mode=TimingMode.LOCKSTEP,
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, repeats: int, device: torch.device) -> np.ndarray:
    out = np.empty(repeats)
    for i in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        out[i] = time.perf_counter() - t0
    return out * 1e3


def bench_preset(
    preset: str, description: RigDescription, device: str, repeats: int, window: int, threads: int | None,
    overrides: dict | None = None,
) -> dict:
    """Times (ms: median, p90) and parameter count of one topology preset on a rig description."""
    config = AIConfig(topology=preset, device=device, window=window, threads=threads, **(overrides or {}))
    controller = AIController(config)
    controller.reset(description)
    learner = controller.learner
    rng = np.random.default_rng(0)
    frame_image = rng.random((description.image.height, description.image.width), dtype=np.float32)
    u = np.zeros(controller.space.dimension)

    def inference_step() -> None:
        learner.load_image(frame_image)
        learner.set_extra(0.5, u)
        learner.infer()

    def training_update() -> None:
        learner.update(learner.window)

    for _ in range(window):
        inference_step()
        learner.record(rng.uniform(-0.1, 0.1, u.shape), 0.01)
    warm = max(10, repeats // 10)
    _timed(inference_step, warm, learner.device)
    infer_ms = _timed(inference_step, repeats, learner.device)
    _timed(training_update, warm, learner.device)
    update_ms = _timed(training_update, repeats, learner.device)
    return {
        "parameters": controller.parameter_count(),
        "topology": {k: list(v) if isinstance(v, tuple) else v for k, v in controller.topology().items()},
        "inference_ms": float(np.median(infer_ms)),
        "inference_p90_ms": float(np.percentile(infer_ms, 90)),
        "train_update_ms": float(np.median(update_ms)),
        "train_update_p90_ms": float(np.percentile(update_ms, 90)),
    }


def bench_ai(
    presets: tuple[str, ...] = ("paper", "compact"),
    device: str = "cpu",
    k: int = 57,
    image: tuple[int, int] = (256, 256),
    repeats: int = 200,
    window: int = 4,
    threads: int | None = None,
    overrides: dict | None = None,
) -> dict:
    """Inference-step and training-update times (ms: median, p90) and parameter counts per topology preset."""
    description = bench_description(k, image)
    results: dict = {"device": device, "k": k, "image": list(image), "window": window, "threads": threads}
    for preset in presets:
        results[preset] = bench_preset(preset, description, device, repeats, window, threads, overrides)
    return results
