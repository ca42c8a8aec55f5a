"""One experiment end to end: its runs (resumable, parallel if asked), its numbers, figures and summary.json.

Output layout under ``out``::

    <preset>/<experiment>/summary.json     the numbers, the paper's, run list, times, machine
    <preset>/<experiment>/<figure>.png     figures in the paper's layout
    <preset>/<experiment>/runs/<run>/      recording.mcap, trace.npz, config.toml, summary.json of each run
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from powerbeam.experiments.analysis import ANALYSES
from powerbeam.experiments.definitions import experiment
from powerbeam.experiments.figures import FIGURES, NEEDS_NUMBERS
from powerbeam.experiments.runner import machine
from powerbeam.experiments.spec import ExperimentError
from powerbeam.experiments.sweep import EngineKind, choose_engine, run_all
from powerbeam.experiments.variant import Variant
from protocol.files import write_json

SUMMARY = "summary.json"


def check_device(device: str, local: bool = True) -> None:
    """ExperimentError unless ``device`` is ``cpu`` or ``cuda`` available here (``local``) or anywhere (a cluster)."""
    if device == "cpu":
        return
    if device != "cuda":
        raise ExperimentError(f"unknown device {device!r}; choose cpu or cuda")
    if not local:
        return
    import torch

    if not torch.cuda.is_available():
        raise ExperimentError("--device cuda: no CUDA device is available (torch.cuda.is_available() is False)")


def experiment_directory(out: Path, name: str, preset: str, conditioning: str = "image",
                         train_factor: float = 1.0, probes: str = "channels", ai_settings: dict | None = None) -> Path:
    """:meth:`Variant.directory <powerbeam.experiments.variant.Variant.directory>` of these settings."""
    return Variant(preset=preset, conditioning=conditioning, train_factor=train_factor, probes=probes,
                   ai_settings=dict(ai_settings or {})).directory(out, name)


def run_experiment(
    name: str,
    variant: Variant | None = None,
    *,
    out: Path = Path("experiment_results"),
    device: str = "cpu",
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
) -> dict:
    """Run (or resume) experiment ``name`` and write its figures and summary; returns the summary.

    ``workers`` (None: the experiment's default) and ``ray_address`` (None: ``RAY_ADDRESS``) choose where the
    runs execute (powerbeam.experiments.sweep.choose_engine). The ``variant`` (default: the fast preset, seed 1)
    names the runs and the folder; its ``groups`` run only those groups (a part of a sweep, in the same folder:
    the rest resumes it; definitions.runs). Failed runs raise ExperimentError after the
    others finished, naming each; the figures and summary are then not written.
    """
    say = say or (lambda _m: None)
    variant = variant or Variant()
    preset = variant.preset
    definition = experiment(name)
    engine = choose_engine(workers, definition.default_workers, ray_address, device)
    # On a cluster the GPUs are the nodes' (each run asks Ray for one), not necessarily this machine's.
    check_device(device, local=engine.address is None)
    specs = variant.runs(name)
    directory = variant.directory(out, name)
    directory.mkdir(parents=True, exist_ok=True)
    where = ("in process" if engine.kind is EngineKind.LOCAL else f"Ray cluster {engine.address}" if engine.address
             else f"local Ray, {engine.workers} workers")
    say(f"{name} ({preset}): {len(specs)} runs, {sum(s.exchanges for s in specs)} exchanges, "
        f"{where}, into {directory}")
    t0 = time.perf_counter()
    sweep = run_all(specs, directory / "runs", engine=engine, progress=progress, say=say)
    elapsed = time.perf_counter() - t0
    sweep.raise_failures()
    results = sweep.results
    numbers = ANALYSES[name](results)
    writer = FIGURES[name]
    figures = writer(results, directory, numbers) if name in NEEDS_NUMBERS else writer(results, directory)
    summary = {
        "experiment": name,
        "title": definition.title,
        **variant.summary(),
        "seeds": sorted({s.seed for s in specs}),
        "groups": sorted({s.group for s in specs}),
        "device": device,
        "workers": engine.workers,
        "engine": sweep.engine["engine"],
        "cluster": sweep.engine,
        "paper": definition.paper,
        "numbers": numbers,
        "figures": figures,
        "runs": {run: _run_entry(r, directory) for run, r in results.items()},
        "runs_wall_s": sum(r.summary["wall_s"] for r in results.values()),
        "elapsed_s": elapsed,
        "resumed_runs": sum(r.skipped for r in results.values()),
        "machine": machine(),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    write_json(directory / SUMMARY, summary)
    return summary


def _run_entry(r, directory: Path) -> dict:
    """One run's line in the experiment summary."""
    return {
        "label": r.spec.label,
        "controller": r.spec.controller,
        "seed": r.spec.seed,
        "group": r.spec.group,
        "directory": str(r.directory.relative_to(directory)),
        "teacher": r.spec.teacher,
        "network_from": r.spec.network_from,
        "skipped": r.skipped,
        "exchanges": r.summary["exchanges"],
        "simulated_s": r.summary["simulated_s"],
        "mean_metric": r.summary["mean_metric"],
        "phases": r.summary["phases"],
        "wall_s": r.summary["wall_s"],
        "seconds_per_exchange": r.summary["seconds_per_exchange"],
        "recording_messages": r.summary["recording"]["messages"],
        "recording_dropped": r.summary["recording"]["dropped"],
    }
