"""How long an experiment would take here, from per-exchange costs measured on this machine.

Running the ``paper`` preset on a 2-core CPU takes hours (figure 8) to weeks (figure 11),
so before (or instead of) running it, :func:`estimate` builds each distinct kind of run of
the experiment (rig configuration x controller), times a few dozen exchanges in each mode
(iterating/training: APPLY + MEASURE with the controller's update; inference/hold: APPLY
only), and multiplies by the exchanges of every run. The set-up (FFT plans, screens,
J_vac when not cached) is timed too and counted once per run.
"""

from __future__ import annotations

import heapq
import json
import os
import time
from pathlib import Path

from controller.registry import controller_info
from powerbeam.experiments.runner import machine, plant_settings, resolve_settings
from powerbeam.experiments.spec import RunSpec
from powerbeam.experiments.sweep import next_ready, queue_order
from powerbeam.experiments.variant import Variant
from protocol.files import write_json

WARMUP = 8
MEASURED = 24
"""Exchanges timed per mode: three AI weight updates (every N_ws = 4 steps, 8 exchanges) when training."""


def _cost_key(spec: RunSpec) -> str:
    """Runs with the same key cost the same per exchange (Cn2, wind speed, seed and rates do not matter)."""
    plant = {k: v for k, v in spec.plant.items() if k not in ("cn2", "wind_speed_m_s")}
    settings = {k: v for k, v in spec.settings.items() if k in ("space", "topology", "zernike_order")}
    return json.dumps([spec.scenario, spec.preset, plant, spec.controller, settings], sort_keys=True)


def _time_mode(spec: RunSpec, device: str, training: bool) -> tuple[float, float]:
    """(set-up seconds, seconds per exchange) of ``spec``'s rig and controller, training/iterating or not."""
    from controller.registry import build_controller
    from plant.scenarios import make_rig
    from powerbeam.loop import run_inprocess

    rig = make_rig(spec.scenario, preset=spec.preset, overrides=plant_settings(spec, device, None),
                   rig_name=spec.scenario, seed=spec.seed)
    t0 = time.perf_counter()
    rig.configure()
    setup = time.perf_counter() - t0
    description = rig.describe()
    name = spec.controller if training or controller_info(spec.controller).learns else "none"
    settings = resolve_settings(spec, device) if name == spec.controller else {}
    settings.pop("train_exchanges", None)
    if controller_info(name).learns and not training:
        settings["train_exchanges"] = 0
    controller = build_controller(name, description, settings, seed=spec.seed)
    marks: list[float] = []

    def on_frame(_frame, _command) -> None:
        marks.append(time.perf_counter())

    run_inprocess(rig, controller, WARMUP + MEASURED, on_frame=on_frame)
    return setup, (marks[-1] - marks[WARMUP - 1]) / MEASURED


def scheduled_wall(queue: list[RunSpec], durations: dict[str, float], slots: int) -> float:
    """Wall time of the sweep driver's schedule of ``queue`` (in its order, :func:`~powerbeam.experiments.sweep.
    queue_order`) with these run ``durations`` on ``slots`` equal workers: each free slot takes the run the driver
    would (:func:`~powerbeam.experiments.sweep.next_ready`), a run fitted to a teacher once that has finished."""
    slots = max(slots, 1)
    pending = list(queue)
    finished: dict[str, float] = {}
    running: list[tuple[float, str]] = []  # (end, name), a heap
    now = 0.0
    while pending or running:
        while len(running) < slots:
            spec = next_ready(pending, finished, [], {name for _, name in running})
            if spec is None:
                break
            heapq.heappush(running, (now + durations[spec.name], spec.name))
        if not running:  # nothing could start (the driver fails such runs)
            break
        now, name = heapq.heappop(running)
        finished[name] = now
    return now


def default_slots(device: str) -> int:
    """Runs at once per node: one per core (each run declares one CPU), one per node with ``cuda`` (one GPU)."""
    return 1 if device == "cuda" else (os.cpu_count() or 1)


def estimate(name: str, variant: Variant, device: str = "cpu", say=None, nodes: int = 1,
             per_node: int | None = None) -> dict:
    """Estimated wall time of experiment ``name`` in ``variant``: one run after another on this machine, and on
    ``nodes`` nodes like this one running ``per_node`` runs each (default :func:`default_slots`).

    The SPGD clone's fit (controller.ai.supervised; about a minute per 10^4 frames on fast) is
    not included: only its inference exchanges are. The wall time is the sweep driver's schedule of these
    costs (:func:`scheduled_wall`): runs in its queue order, each fitted to a teacher once that has finished.
    """
    if nodes < 1 or (per_node is not None and per_node < 1):
        from powerbeam.experiments.spec import ExperimentError

        raise ExperimentError(f"--nodes and --workers must be >= 1, got {nodes} and {per_node}")
    per_node = per_node or default_slots(device)
    say = say or (lambda _m: None)
    specs = variant.runs(name)
    costs: dict[str, dict] = {}
    for spec in specs:
        key = _cost_key(spec)
        if key in costs:
            continue
        say(f"timing {spec.controller} on {spec.scenario}/{spec.preset} {spec.plant}")
        setup, iterate = _time_mode(spec, device, training=True)
        apply = iterate if not spec.two_step else _time_mode(spec, device, training=False)[1]
        costs[key] = {"example_run": spec.name, "setup_s": setup, "iterate_s_per_exchange": iterate,
                      "apply_s_per_exchange": apply}
    per_run = {}
    for spec in specs:
        c = costs[_cost_key(spec)]
        iterating = spec.train_exchanges if spec.two_step else spec.exchanges
        per_run[spec.name] = (c["setup_s"] + iterating * c["iterate_s_per_exchange"]
                              + (spec.exchanges - iterating) * c["apply_s_per_exchange"])
    total = sum(per_run.values())
    slots = nodes * per_node
    wall = scheduled_wall(queue_order(specs), per_run, slots)
    return {
        "experiment": name, "preset": variant.preset, "device": device, "conditioning": variant.conditioning,
        "ai_settings": dict(variant.ai_settings),
        "seeds": sorted({s.seed for s in specs}), "clone_fits_excluded": sum(s.teacher is not None for s in specs),
        "runs": len(specs), "exchanges": sum(s.exchanges for s in specs),
        "costs": list(costs.values()), "per_run_s": per_run,
        "total_s": total, "total_h": total / 3600, "total_days": total / 86400,
        "nodes": nodes, "runs_per_node": per_node, "wall_s": wall, "wall_h": wall / 3600, "wall_days": wall / 86400,
        "machine": machine(),
    }


def write_estimate(directory: Path, result: dict) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "estimate.json"
    return write_json(path, result)
