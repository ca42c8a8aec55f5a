"""An experiment's independent runs, one after another in this process or as Ray tasks (local or a cluster).

Runs share nothing (each builds its own rig and controller from its spec), so they are
scheduled as independent tasks. The engine is chosen by :func:`choose_engine`:

- ``local``: ``--workers 1`` and no cluster address: the runs go one after another in this
  process, with the caller's threads, and Ray is not imported;
- ``ray``: ``--workers N > 1`` starts an embedded Ray instance on this machine (N CPUs,
  loopback only, no dashboard: powerbeam.experiments.ray_engine); an address (``--ray-address``
  or Ray's own ``RAY_ADDRESS``) connects to an existing cluster instead.

Either way finished runs (a summary with the same spec, powerbeam.experiments.runner.finished)
are skipped before anything starts, so an interrupted or partly failed sweep resumes with the
same command; a run fitted to a teacher's recording (the SPGD clone) starts once its teacher has
finished and a worker is free, the runs without a teacher going first (:func:`next_ready`). A run that
fails for its own reasons is reported by name with its last line and does not stop the others; a run
whose Ray node dies is retried on another node. Progress is one bar over the sweep on stderr (runs done
of total, with the ETA) and the runs in progress.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from powerbeam.experiments.runner import RunResult, finished, run_spec
from powerbeam.experiments.spec import ExperimentError, RunSpec

RAY_ADDRESS_ENV = "RAY_ADDRESS"
"""Ray's own convention for the address of an existing cluster (``ray start --head`` prints it)."""


class EngineKind(StrEnum):
    """Where an experiment's runs execute (the summary's ``engine``)."""

    LOCAL = "local"
    """One after another in this process."""
    RAY = "ray"
    """Ray tasks: an embedded instance, or a cluster."""


@dataclass(frozen=True)
class Engine:
    """Where an experiment's runs execute: ``local`` (in process) or ``ray`` (embedded or a cluster)."""

    kind: EngineKind
    workers: int
    """local: 1; embedded Ray: its CPUs; cluster: the most runs in flight (0: as many as the cluster takes)."""
    address: str | None = None
    """The cluster's address (None: in process, or an embedded instance started for this sweep)."""
    device: str = "cpu"
    threads: int = 1
    """CPUs (torch and FFTW threads) per run, the ``num_cpus`` each Ray task declares."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", EngineKind(self.kind))  # "local" / "ray" from callers' data too

    @property
    def gpus_per_run(self) -> int:
        """The ``num_gpus`` each Ray task declares: one with ``cuda``."""
        return 1 if self.device == "cuda" else 0


def choose_engine(workers: int | None, default_workers: int, address: str | None = None, device: str = "cpu",
                  threads: int = 1) -> Engine:
    """The engine for ``--workers`` (None: the experiment's default) and ``--ray-address`` (None: ``RAY_ADDRESS``).

    An address always means Ray on that cluster (``--workers`` then caps the runs in flight); otherwise one
    worker runs in process and more start an embedded Ray instance with that many CPUs.
    """
    if workers is not None and workers < 1:
        raise ExperimentError(f"workers must be >= 1, got {workers}")
    address = address or os.environ.get(RAY_ADDRESS_ENV) or None
    if address is not None:
        return Engine(EngineKind.RAY, workers or 0, address, device, threads)
    count = default_workers if workers is None else workers
    return Engine(EngineKind.LOCAL if count <= 1 else EngineKind.RAY, count, None, device, threads)


@dataclass
class Failure:
    """A run that did not finish: its name and the last line of its error."""

    name: str
    message: str


@dataclass
class SweepResult:
    """Every run's result (finished or resumed) by name, the failures, and where the runs executed."""

    results: dict[str, RunResult]
    failures: list[Failure] = field(default_factory=list)
    engine: dict = field(default_factory=dict)
    """``{"engine": "local" | "ray", "address", "nodes": [...], "resources": {...}}`` (the summary's record)."""

    def raise_failures(self) -> None:
        """ExperimentError naming every failed run (their finished siblings are kept for a resume)."""
        if self.failures:
            lines = "; ".join(f"{f.name}: {f.message}" for f in self.failures)
            raise ExperimentError(f"{len(self.failures)} run(s) failed ({lines}); the finished runs are kept, "
                                  "the same command reruns the others")


class SweepBar:
    """One progress bar over the sweep (runs done of total, fractional while runs progress) and the runs in
    progress as its postfix; ``report(name, done, total, text)`` is each run's ``on_progress``, called every few hundred
    exchanges (in process directly, from Ray tasks through an actor)."""

    def __init__(self, total: int, enabled: bool, done: int = 0, label: str = "sweep") -> None:
        from tqdm import tqdm

        self.finished = done
        self.running: dict[str, tuple[int, int, str]] = {}
        self.bar = tqdm(total=total, initial=done, unit="run", desc=label, dynamic_ncols=True, mininterval=1.0,
                        disable=not enabled, bar_format="{l_bar}{bar}| {n:.1f}/{total} runs [{elapsed}<{remaining}]"
                        "{postfix}")

    def report(self, name: str, done: int, total: int, text: str = "") -> None:
        self.running[name] = (done, total, text)
        self._refresh()

    def update(self, running: dict[str, tuple[int, int, str]]) -> None:
        self.running = dict(running)
        self._refresh()

    def run_finished(self, name: str) -> None:
        self.running.pop(name, None)
        self.finished += 1
        self._refresh()

    def _refresh(self) -> None:
        partial = sum(d / t for d, t, _ in self.running.values() if t)
        self.bar.n = self.finished + partial
        now = ", ".join(f"{n} {100 * d / max(t, 1):.0f}%{' ' + x if x else ''}"
                        for n, (d, t, x) in sorted(self.running.items()))
        self.bar.set_postfix_str(now, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def last_line(exc: BaseException) -> str:
    """The last line of an error as a user reads it: ``Type: message``."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[-1] if text else ''}".rstrip(": ")


def queue_order(pending: list[RunSpec]) -> list[RunSpec]:
    """The order runs are offered in: the experiment's, each run that depends on another (RunSpec.depends_on: a
    clone fitted to its teacher's recording, a test loading a trained network) moved to just after that run.

    :func:`next_ready` takes the first run that can start, so a dependent run starts as soon as its dependency
    has finished, not after every independent run of the sweep."""
    names = {p.name for p in pending}
    dependents: dict[str, list[RunSpec]] = {}
    for p in pending:
        if p.depends_on in names:
            dependents.setdefault(p.depends_on, []).append(p)
    order: list[RunSpec] = []

    def place(spec: RunSpec) -> None:
        order.append(spec)
        for dependent in dependents.get(spec.name, []):
            place(dependent)

    for p in pending:
        if p.depends_on not in names:
            place(p)
    return order + [p for p in pending if p not in order]  # runs that wait on each other: next_ready fails them


def _unfinished(spec: RunSpec) -> str:
    if spec.teacher is not None:
        return f"its teacher run {spec.teacher} did not finish"
    return f"the run whose network it loads, {spec.network_from}, did not finish"


def next_ready(queue: list[RunSpec], results: dict, failures: list[Failure], running: set[str]) -> RunSpec | None:
    """Take the first run of ``queue`` that can start now (it depends on no run, or that run finished: its
    teacher, or the run whose network it loads) and return it; None if none can. A queued run whose dependency
    cannot finish any more (it failed, or is neither finished, queued nor running) fails with that reason and
    leaves the queue, so a sweep never waits for it."""
    waiting = {spec.name for spec in queue} | running
    for spec in list(queue):
        teacher = spec.depends_on
        if teacher is None or teacher in results:
            queue.remove(spec)
            return spec
        if teacher not in waiting:
            queue.remove(spec)
            failures.append(Failure(spec.name, _unfinished(spec)))
    if not running:  # nothing runs and nothing can start: the rest wait on each other
        failures.extend(Failure(spec.name, _unfinished(spec)) for spec in queue)
        queue.clear()
    return None


def run_all(
    specs: list[RunSpec],
    runs_dir: Path,
    *,
    engine: Engine | None = None,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run (or load) every spec on ``engine`` (default: in process); results by run name, in the order of ``specs``."""
    engine = engine or Engine(EngineKind.LOCAL, 1)
    runs_dir = Path(runs_dir)
    results: dict[str, RunResult] = {}
    pending: list[RunSpec] = []
    for spec in specs:
        done = finished(runs_dir / spec.name, spec)
        if done is not None:
            results[spec.name] = RunResult(spec, done, runs_dir / spec.name, skipped=True)
        else:
            pending.append(spec)
    bar = SweepBar(len(specs), progress and bool(pending), done=len(results))
    failures: list[Failure] = []
    try:
        if not pending:  # everything finished before: nothing to start
            info = {"engine": engine.kind, "address": engine.address, "nodes": None, "resources": None,
                    "resumed": True}
        elif engine.kind is EngineKind.LOCAL:
            info = {"engine": EngineKind.LOCAL, "address": None, "nodes": None, "resources": {"CPU": engine.threads}}
            _run_local(queue_order(pending), runs_dir, engine, results, failures, bar)
        elif engine.address is None:
            from powerbeam.experiments.ray_engine import run_embedded

            info = run_embedded(queue_order(pending), runs_dir, engine, results, failures, bar, say)
        else:
            from powerbeam.experiments.ray_engine import run_ray

            info = run_ray(queue_order(pending), runs_dir, engine, results, failures, bar)
    finally:
        bar.close()
    ordered = {spec.name: results[spec.name] for spec in specs if spec.name in results}
    return SweepResult(ordered, failures, info)


def _run_local(queue: list[RunSpec], runs_dir: Path, engine: Engine, results: dict, failures: list[Failure],
               bar: SweepBar) -> None:
    queue = list(queue)
    while (spec := next_ready(queue, results, failures, set())) is not None:
        t0 = time.perf_counter()
        try:
            results[spec.name] = run_spec(spec, runs_dir, device=engine.device, threads=None,
                                          on_progress=bar.report)
        except Exception as exc:  # noqa: BLE001 - one run's own failure must not stop the sweep
            failures.append(Failure(spec.name, f"{last_line(exc)} (after {time.perf_counter() - t0:.0f} s)"))
        bar.run_finished(spec.name)
