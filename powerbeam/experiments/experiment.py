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
from powerbeam.experiments.definitions import experiment, runs
from powerbeam.experiments.figures import FIGURES
from powerbeam.experiments.runner import machine
from powerbeam.experiments.spec import ExperimentError
from powerbeam.experiments.sweep import run_all
from protocol.files import write_json

SUMMARY = "summary.json"


def check_device(device: str) -> None:
    """ExperimentError unless ``device`` is ``cpu`` or an available ``cuda``."""
    if device == "cpu":
        return
    if device != "cuda":
        raise ExperimentError(f"unknown device {device!r}; choose cpu or cuda")
    import torch

    if not torch.cuda.is_available():
        raise ExperimentError("--device cuda: no CUDA device is available (torch.cuda.is_available() is False)")


def experiment_directory(out: Path, name: str, preset: str, conditioning: str = "image",
                         train_factor: float = 1.0) -> Path:
    """``<out>/<preset>/<experiment>``; ``<preset>-paper-literal`` for that conditioning, ``<preset>-train<F>x``
    for a longer training."""
    folder = preset if conditioning == "image" else f"{preset}-{conditioning}"
    if train_factor != 1.0:
        folder += f"-train{train_factor:g}x"
    return Path(out) / folder / name


def run_experiment(
    name: str,
    *,
    preset: str = "fast",
    seed: int = 1,
    seeds: int = 1,
    conditioning: str = "image",
    train_factor: float = 1.0,
    out: Path = Path("experiment_results"),
    device: str = "cpu",
    workers: int | None = None,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
) -> dict:
    """Run (or resume) experiment ``name`` and write its figures and summary; returns the summary."""
    say = say or (lambda _m: None)
    check_device(device)
    definition = experiment(name)
    specs = runs(name, preset, seed, seeds, conditioning, train_factor)
    directory = experiment_directory(out, name, preset, conditioning, train_factor)
    directory.mkdir(parents=True, exist_ok=True)
    workers = definition.default_workers if workers is None else workers
    if workers < 1:
        raise ExperimentError(f"workers must be >= 1, got {workers}")
    say(f"{name} ({preset}): {len(specs)} runs, {sum(s.exchanges for s in specs)} exchanges, "
        f"{workers} worker(s), into {directory}")
    t0 = time.perf_counter()
    results = run_all(specs, directory / "runs", workers=workers, device=device, progress=progress)
    elapsed = time.perf_counter() - t0
    numbers = ANALYSES[name](results)
    writer = FIGURES[name]
    figures = writer(results, directory, numbers) if name == "fig11" else writer(results, directory)
    summary = {
        "experiment": name,
        "title": definition.title,
        "preset": preset,
        "seed": seed,
        "seeds": sorted({s.seed for s in specs}),
        "conditioning": conditioning,
        "train_factor": train_factor,
        "device": device,
        "workers": workers,
        "paper": definition.paper,
        "numbers": numbers,
        "figures": figures,
        "runs": {
            run: {
                "label": r.spec.label,
                "controller": r.spec.controller,
                "seed": r.spec.seed,
                "group": r.spec.group,
                "directory": str(r.directory.relative_to(directory)),
                "teacher": r.spec.teacher,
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
            for run, r in results.items()
        },
        "runs_wall_s": sum(r.summary["wall_s"] for r in results.values()),
        "elapsed_s": elapsed,
        "resumed_runs": sum(r.skipped for r in results.values()),
        "machine": machine(),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    write_json(directory / SUMMARY, summary)
    return summary
