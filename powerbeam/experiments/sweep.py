"""Independent runs in parallel across the local cores (the figure 11 sweep; any experiment's runs).

Runs share nothing (each builds its own rig and controller from its spec), so a
``ProcessPoolExecutor`` runs them side by side; each worker pins torch and FFTW to
``threads`` (1 by default) so N workers use N cores instead of fighting over them.
Finished runs (a summary with the same spec) are skipped before any worker starts.
With one worker the runs go one after another in this process, with the caller's threads.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from powerbeam.experiments.runner import RunResult, finished, run_spec
from powerbeam.experiments.spec import RunSpec

_slot: int = 0


def _init_worker(slots) -> None:
    global _slot
    _slot = slots.get()


def _run_in_worker(spec: RunSpec, runs_dir: Path, device: str, threads: int, progress: bool) -> RunResult:
    return run_spec(spec, runs_dir, device=device, threads=threads, progress=progress, position=_slot)


def run_all(
    specs: list[RunSpec],
    runs_dir: Path,
    *,
    workers: int = 1,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, RunResult]:
    """Run (or load) every spec; results by run name, in the order of ``specs``."""
    runs_dir = Path(runs_dir)
    results: dict[str, RunResult] = {}
    pending: list[RunSpec] = []
    for spec in specs:
        done = finished(runs_dir / spec.name, spec)
        if done is not None:
            results[spec.name] = RunResult(spec, done, runs_dir / spec.name, skipped=True)
        else:
            pending.append(spec)
    # Runs fitted to a teacher's recording (the supervised bound) go after every other run.
    for stage in ([s for s in pending if s.teacher is None], [s for s in pending if s.teacher is not None]):
        _run_stage(stage, runs_dir, results, workers, device, threads, progress)
    return {spec.name: results[spec.name] for spec in specs}


def _run_stage(pending: list[RunSpec], runs_dir: Path, results: dict, workers: int, device: str,
               threads: int | None, progress: bool) -> None:
    if workers <= 1 or len(pending) <= 1:
        for spec in pending:
            results[spec.name] = run_spec(spec, runs_dir, device=device, threads=threads, progress=progress)
        return
    # spawn: a clean interpreter per worker (torch and FFTW threads do not survive fork well).
    context = multiprocessing.get_context("spawn")
    count = min(workers, len(pending))
    with context.Manager() as manager:
        slots = manager.Queue()
        for i in range(count):
            slots.put(i)  # each worker's progress bar gets its own terminal line
        with ProcessPoolExecutor(count, mp_context=context, initializer=_init_worker, initargs=(slots,)) as pool:
            futures = [pool.submit(_run_in_worker, s, runs_dir, device, threads or 1, progress) for s in pending]
            for future in as_completed(futures):
                result = future.result()
                results[result.spec.name] = result
