"""Benchmark of the plant: one propagation against the bare FFTs it needs, and frames/s, per backend.

The FFT floor is the same number of 2-D transforms (one forward and one inverse per
vacuum step of the split-step propagation), of the same size, in the same workspace
and library, timed in the same run. The ratio propagation / floor measures the cost
of everything else (transfer-function, screen and absorber products, sub-pixel ramps).
Frames/s time full ``BeamRig.measure`` calls at consecutive time steps (screen motion,
transmitter field, propagation, PVA image and metric), from the median frame time.
Floor and propagation are best-of-``repeats`` (the least disturbed by other load); ``passes``
adds the time of each pass inside a propagation (:func:`pass_breakdown`), which says where the
rest goes. J is left un-normalized
(no J_vac optimization) since only time matters here. ``powerbeam bench plant`` calls :func:`bench_plant`.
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


def _until_positive(measure, attempts: int = 10) -> list[float]:
    """[floor + copy, propagation + copy, copy] (the best of each so far) from ``measure`` until both differences
    with the copy are > 0, at most ``attempts`` more times. With few rounds one disturbed copy (a context
    switch) can take longer than a whole floor, and the difference would be no time at all: measure again and
    keep the best of every round."""
    best = measure()
    for _ in range(attempts):
        if best[0] > best[2] and best[1] > best[2]:
            break
        best = [min(a, b) for a, b in zip(best, measure(), strict=True)]
    return best


PASSES = (("forward", "forward FFT"), ("inverse", "inverse FFT"), ("multiply", "transfer function or absorber"),
          ("absorb_screen", "absorber and screen"), ("multiply_outer", "shifted transfer function"))
"""The passes of a propagation :func:`pass_breakdown` times: (method, what it does)."""


COLD_FLUSH_BYTES = 64 << 20
"""What :func:`pass_breakdown` reads between the calls it times cold: twice this machine kind's L3."""


def pass_breakdown(prop, field, screens, shifts, rounds: int, sync) -> dict[str, dict[str, float]]:
    """Time each pass inside ``rounds`` propagations: {method: {"calls": per propagation, "us": median
    microseconds per propagation, "alone_us": median microseconds of one call repeated in a tight loop on
    the same arrays, "cold_us": the same call after reading 64 MiB of other data}}, plus "python" (the
    propagation less its timed passes: the shift factors, the op loop and the timing's own ~2 us per call).

    The workspace's transforms and the backend's products are wrapped for the duration (instance
    attributes, removed after), each call timed with a device sync; a pass called inside another
    (a backend's two-pass fallback calling ``multiply``) counts as the outer one only. "alone_us"
    against "us" / "calls" says how much of a pass is the cache it finds inside a propagation.
    """
    be = prop.backend
    ws = prop.workspace(None if field.ndim == 2 else field.shape[0])
    sums: dict[str, float] = {}
    calls: dict[str, int] = {}
    last: dict[str, tuple] = {}
    originals: dict[str, Any] = {}
    depth = [0]

    def timed(obj, name: str):
        fn = originals[name] = getattr(obj, name)

        def wrapper(*args, **kwargs):
            if depth[0]:
                return fn(*args, **kwargs)
            last[name] = (args, kwargs)
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                sync()
                sums[name] = sums.get(name, 0.0) + time.perf_counter() - t0
                calls[name] = calls.get(name, 0) + 1
                depth[0] -= 1

        setattr(obj, name, wrapper)

    owners = [(ws, n) if n in ("forward", "inverse") else (be, n) for n, _ in PASSES]
    per_round: dict[str, list[float]] = {n: [] for n, _ in PASSES}
    per_round["python"] = []
    for obj, name in owners:
        timed(obj, name)
    try:
        for _ in range(rounds + 1):  # the first round warms up
            sums.clear()
            calls.clear()
            be.copy_into(ws.space, field)
            t0 = time.perf_counter()
            prop.propagate(ws.space, screens, shifts)
            sync()
            total = time.perf_counter() - t0
            for name, _ in PASSES:
                per_round[name].append(sums.get(name, 0.0))
            per_round["python"].append(total - sum(sums.values()))
        counts = dict(calls)
    finally:
        for obj, name in owners:
            del obj.__dict__[name]
    flush = np.ones(COLD_FLUSH_BYTES, np.uint8)

    def median_us(name: str, calls: int, skip: int, before=None) -> float:
        """The last call of ``name`` on its own arrays, ``calls`` times (``before`` each), median in us of
        all but the first ``skip``."""
        args, kwargs = last[name]
        times = []
        for _ in range(calls):
            if before is not None:
                before()
            t0 = time.perf_counter()
            originals[name](*args, **kwargs)
            sync()
            times.append(time.perf_counter() - t0)
        return float(np.median(times[skip:])) * 1e6

    # Over and over: caches hot; then after other data has pushed the arrays out of every cache: memory speed.
    alone = {name: median_us(name, 25, 5) for name in last}
    cold = {name: median_us(name, 7, 2, lambda: np.add.reduce(flush)) for name in last}
    return {name: {"calls": counts.get(name, 0), "us": float(np.median(v[1:])) * 1e6, "alone_us": alone.get(name),
                   "cold_us": cold.get(name)}
            for name, v in per_round.items()}


def hot_cache_ratio(passes: dict[str, dict[str, float]]) -> float:
    """What a propagation would cost against its FFTs if every pass ran as fast as alone on hot caches:
    (FFTs + element-wise passes, each ``calls x alone_us``, + the rest as measured) / (the FFTs, ``calls x
    alone_us``), from :func:`pass_breakdown`'s result. Near the measured ratio, the passes themselves are the
    cost; far below it, where their arrays are when they run (cache residency) is."""
    ffts = sum(passes[name]["calls"] * passes[name]["alone_us"] for name in ("forward", "inverse"))
    products = sum(p["calls"] * p["alone_us"] for name, p in passes.items()
                   if name not in ("forward", "inverse", "python") and p["calls"])
    return (ffts + products + passes["python"]["us"]) / ffts


def bench_case(preset: str, backend: str, repeats: int = 5, frames: int = 20, passes: bool = False,
               **overrides: Any) -> dict:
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
    floor_copy_s, prop_copy_s, copy_s = _until_positive(
        lambda: _best_interleaved([bounded_floor, propagate, copy_only], repeats, sync))
    floor_s, prop_s = floor_copy_s - copy_s, prop_copy_s - copy_s

    breakdown = pass_breakdown(prop, u0, screens, shifts, max(repeats, 5), sync) if passes else None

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
        "passes": breakdown,
        "hot_cache_ratio": hot_cache_ratio(breakdown) if breakdown else None,
    }


def bench_plant(
    presets: Sequence[str] = ("fast", "paper"),
    backends: Sequence[str] = ("fftw", "torch"),
    repeats: int = 5,
    frames: int = 20,
    passes: bool = False,
    **overrides: Any,
) -> dict:
    """Benchmark every preset x backend; returns {"cases": [...], "numpy": version, ...}; ``passes`` adds
    each case's :func:`pass_breakdown`."""
    import torch

    cases = [bench_case(p, b, repeats, frames, passes, **overrides) for p in presets for b in backends]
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
    for c in result["cases"]:
        if not c.get("passes"):
            continue
        lines.append(f"passes of one propagation, {c['preset']} / {c['backend']} (median us per propagation; "
                     "per call inside it, alone on hot caches, alone after 64 MiB of other data):")
        for name, what in (*PASSES, ("python", "the rest (shift factors, Python)")):
            p = c["passes"][name]
            per = (f"{p['us'] / p['calls']:8.1f} per call, {p['alone_us']:8.1f} hot, {p['cold_us']:8.1f} cold"
                   if p["calls"] else "")
            lines.append(f"  {what:38} {p['calls']:3d} x {p['us']:9.1f} us {per}")
        lines.append(f"  every pass as fast as alone: {c['hot_cache_ratio']:.2f} x the FFTs alone "
                     f"(measured: {c['ratio_to_floor']:.2f} x the floor)")
    return "\n".join(lines)
