"""Benchmark of the plant: one propagation against the bare FFTs it needs, and frames/s, per backend.

The FFT floor is the same number of 2-D transforms (one forward and one inverse per
vacuum step of the split-step propagation), of the same size, in the same workspace
and library, timed in the same run. The ratio propagation / floor measures the cost
of everything else (transfer-function, screen and absorber products, sub-pixel ramps).
Frames/s time full ``BeamRig.measure`` calls at consecutive time steps (screen motion,
transmitter field, propagation, PVA image and metric), from the median frame time.
Floor and propagation are best-of-``repeats`` (the least disturbed by other load). J is left un-normalized
(no J_vac optimization) since only time matters here. ``powerbeam bench plant`` and
scripts/bench_plant.py call :func:`bench_plant`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from plant.beam import make_beam_rig


def _best_interleaved(fns: list, repeats: int, sync) -> list[float]:
    """Best wall time of each function over ``repeats`` rounds, calling them in turn, seconds.

    Interleaving makes the compared timings see the same (shared-machine) load; the best
    of many is the least disturbed one.
    """
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            sync()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def bench_case(preset: str, backend: str, repeats: int = 5, frames: int = 20, **overrides: Any) -> dict:
    """Time one preset on one backend: set-up, FFT floor, propagation, frames/s."""
    kw: dict[str, Any] = {"backend": backend, "duration_s": 0.5}
    kw.update(overrides)
    t0 = time.perf_counter()
    rig = make_beam_rig(preset, **kw)
    rig.setup(normalize=False)
    setup_s = time.perf_counter() - t0
    be, prop = rig.backend, rig.propagator
    sync = be.synchronize
    ws = prop.workspace()
    steps = prop.num_steps
    u = rig.fiber.focus_control(rig.config.wavelength_m, rig.config.distance_m)
    u0 = rig.fiber.transmitter_field(u)

    def floor() -> None:
        # Forwards then inverses: the same transforms as a propagation, and the data stays bounded.
        for _ in range(steps):
            ws.forward()
        for _ in range(steps):
            ws.inverse()

    screens, shifts = rig.screens_at(0.0123)

    def bounded_floor() -> None:
        be.copy_into(ws.space, u0)
        floor()

    def propagate() -> None:
        be.copy_into(ws.space, u0)
        prop.propagate(ws.space, screens, shifts)

    def copy_only() -> None:
        be.copy_into(ws.space, u0)

    # Warm-up: the first calls on a fresh machine pay for planning, page faults and cold caches
    # (one fresh-clone run measured a 57 ms floor against a 6 ms propagation after a single warm call).
    for _ in range(3):
        propagate()
        bounded_floor()
        copy_only()
    floor_copy_s, prop_copy_s, copy_s = _best_interleaved([bounded_floor, propagate, copy_only], repeats, sync)
    floor_s, prop_s = floor_copy_s - copy_s, prop_copy_s - copy_s

    dt = rig.config.time_step_s
    for _ in range(3):
        rig.measure(u, 0.0)
    per_frame = []
    for i in range(frames):
        t0 = time.perf_counter()
        rig.measure(u, (i + 1) * dt)
        sync()
        per_frame.append(time.perf_counter() - t0)
    # The median resists other load on a shared machine; the mean is reported too.
    frame_s = float(np.median(per_frame))
    return {
        "preset": preset,
        "backend": backend,
        "device": be.device,
        "grid": rig.config.grid_size,
        "screens": rig.config.num_screens,
        "fft_pairs": steps,
        "setup_s": setup_s,
        "fft_floor_s": floor_s,
        "propagation_s": prop_s,
        "ratio_to_floor": prop_s / floor_s,
        "measure_s": frame_s,
        "measure_best_s": float(min(per_frame)),
        "frames_per_s": 1.0 / frame_s,
        "frames_per_s_mean": frames / float(sum(per_frame)),
    }


def bench_plant(
    presets: Sequence[str] = ("fast", "paper"),
    backends: Sequence[str] = ("fftw", "torch"),
    repeats: int = 5,
    frames: int = 20,
    **overrides: Any,
) -> dict:
    """Benchmark every preset x backend; returns {"cases": [...], "numpy": version, ...}."""
    import torch

    cases = [bench_case(p, b, repeats, frames, **overrides) for p in presets for b in backends]
    return {
        "cases": cases,
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def format_report(result: dict) -> str:
    """A plain-text table of :func:`bench_plant`'s result."""
    head = f"{'preset':8} {'backend':8} {'grid':>5} {'pairs':>5} {'floor ms':>9} {'prop ms':>8} {'ratio':>6} {'fps':>8}"
    lines = [head]
    for c in result["cases"]:
        lines.append(
            f"{c['preset']:8} {c['backend'] + ('/' + c['device'] if c['device'] != 'cpu' else ''):8} {c['grid']:5d} "
            f"{c['fft_pairs']:5d} {c['fft_floor_s'] * 1e3:9.2f} {c['propagation_s'] * 1e3:8.2f} "
            f"{c['ratio_to_floor']:6.2f} {c['frames_per_s']:8.1f}"
        )
    return "\n".join(lines)
