"""Running one configured experiment run in process: lockstep loop, MCAP recording, progress, resume.

The rig and controller come from the project's registries (``plant.scenarios.make_rig``,
``controller.registry.build_controller``) and run through ``powerbeam.loop.run_inprocess``,
which gives exactly the frame stream of a two-process lockstep run (docs/api.md).
Each run has its own directory with

- ``recording.mcap``: every frame and command, the rig description on ``powerbeam/<rig>/info``,
  phase switches on ``powerbeam/<rig>/phase``, run metadata (powerbeam.experiments.recording);
- ``trace.npz``: the APPLY-frame series the figures use (powerbeam.experiments.trace);
- ``config.toml`` (``config.json`` if a setting is None, which TOML cannot hold): the run as a
  powerbeam.config.RunConfig, so ``powerbeam run --config <run dir>/config.toml`` re-runs it over Zenoh
  (in lockstep its frames are the recording's, bit for bit);
- ``summary.json``: written last, atomically. A run whose summary exists and holds the same
  spec is finished and is skipped (resume after an interruption); any other content of the
  directory is a run that did not finish and is redone from the start.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from controller.registry import controller_info
from powerbeam.config import RunConfig, parse_run_config, toml_representable, write_run_config
from powerbeam.experiments.control import ExperimentController
from powerbeam.experiments.recording import RunRecording
from powerbeam.experiments.spec import RunSpec
from powerbeam.experiments.trace import Trace, TraceBuilder
from protocol.files import write_json
from protocol.messages import Command, FrameFlag, RigDescription
from protocol.session import TransportConfig

SUMMARY = "summary.json"
TRACE = "trace.npz"
RECORDING = "recording.mcap"
DIAGNOSTICS = "diagnostics.json"
NETWORK = "network.pt"
CONFIGS = ("config.toml", "config.json")
PROGRESS_EVERY = 200
"""Exchanges between progress-bar refreshes (a refresh costs ~50 us; an exchange 0.1-150 ms)."""


@dataclass
class RunResult:
    """A finished run: its spec, its summary and where its files are."""

    spec: RunSpec
    summary: dict
    directory: Path
    skipped: bool = False
    """True if the run was finished before (resumed experiment) and not run again."""

    def trace(self) -> Trace:
        return Trace.load(self.directory / TRACE)


def finished(directory: Path, spec: RunSpec) -> dict | None:
    """The summary of a finished run of ``spec`` in ``directory``, else None."""
    path = directory / SUMMARY
    if not (path.is_file() and (directory / TRACE).is_file()):
        return None
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    stored = summary.get("spec")
    if isinstance(stored, dict) and "role" not in stored:
        # A run finished before specs had roles: the role follows from the rest of the spec, which must match.
        stored = {**stored, "role": spec.role.value}
    return summary if stored == spec.to_json() else None


def resolve_settings(spec: RunSpec, device: str) -> dict:
    """The controller settings of a spec.

    ``channel_scale="aperture"`` (the AI's own setting, controller.space.aperture_scale) gives its
    channels the scale SPGD uses: 1 for pistons and 2/d for tilts. ``control="focus"`` (the ``none``
    controller) holds the geometric focus (controller.registry). SPGD with ``train_steps`` holds its control after them
    (``hold_after``, controller.hold). AI runs train for ``train_steps`` (``train_exchanges``), run
    their network on ``device`` with one torch thread (so a re-run over Zenoh computes the same bits),
    and sample their diagnostics (controller.ai.diagnostics) every DIAGNOSTICS_EVERY steps unless the
    spec says otherwise.
    """
    from powerbeam.experiments.definitions import DIAGNOSTICS_EVERY

    settings = dict(spec.settings)
    info = controller_info(spec.controller)
    if info.hold_setting and spec.train_steps is not None:
        settings[info.hold_setting] = spec.train_exchanges
    if info.learns:
        if spec.train_steps is not None:
            settings["train_exchanges"] = spec.train_exchanges
        settings.setdefault("device", device)
        settings.setdefault("threads", 1)
        settings.setdefault("diagnostics_every", DIAGNOSTICS_EVERY.get(spec.scenario, 0))
    return settings


def teacher_frames(path: Path, until_s: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images, applied rig commands, J) of a recording's APPLY frames measured before ``until_s``.

    Probe frames (MEASURE, flag PROBE) are left out: the network is fitted to the control state.
    """
    from protocol.codec import FrameDecoder
    from recorder.reading import RecordingError, RecordingScan

    decode_frame = FrameDecoder()
    images, controls, metrics = [], [], []
    for message in RecordingScan(path).messages(["*/frame"]):
        frame = decode_frame(message.data)
        if frame.flags & FrameFlag.PROBE or (until_s is not None and frame.sim_time_s >= until_s):
            continue
        images.append(np.array(frame.image, dtype=np.float32))
        controls.append(np.array(frame.control, dtype=np.float64))
        metrics.append(frame.metric)
    if not images:
        raise RecordingError(f"{path}: no APPLY frames to fit to")
    return np.stack(images), np.stack(controls), np.asarray(metrics)


def fit_to_teacher(spec: RunSpec, controller, description: RigDescription, runs_dir: Path, directory: Path) -> dict:
    """The SPGD clone's training: the AI ``controller``'s network fitted to its teacher's recording.

    The teacher's frames of its iterating phase (before its ``switch_s``) are the data; the fitted
    network is saved as ``network.pt`` in the run's directory. Returns the fit's report
    (controller.ai.supervised.supervised_fit) with the teacher's name.
    """
    from controller.ai.supervised import supervised_fit

    teacher_dir = Path(runs_dir) / spec.teacher
    summary = json.loads((teacher_dir / SUMMARY).read_text())
    images, commands, metrics = teacher_frames(teacher_dir / RECORDING, summary.get("switch_s"))
    controller.reset(description)
    controls = np.stack([controller.space.from_rig(u) for u in commands])
    report = supervised_fit(controller, images, controls, metrics, seed=spec.seed,
                            tilt_map=controller.space.tilt_map(description), **spec.fit)
    controller.save(directory / NETWORK)
    return {"teacher": spec.teacher, "teacher_mean_metric": summary["mean_metric"], **report}


def as_run_config(spec: RunSpec, plant: dict, settings: dict) -> RunConfig:
    """The run as a RunConfig of ``powerbeam run`` (lockstep; the recorder writes ``run.mcap``)."""
    controller = dict(settings)
    train = controller.pop("train_exchanges", None)
    return parse_run_config({
        "rig": spec.scenario, "seed": spec.seed,
        "plant": {"scenario": spec.scenario, "preset": spec.preset, "settings": plant},
        "controller": {"name": spec.controller, "exchanges": spec.exchanges, "train_exchanges": train,
                       "load": NETWORK if spec.depends_on else None, "settings": controller},
    }, f"run {spec.name}")


def write_config(config: RunConfig, directory: Path) -> Path:
    """``config.toml``, or ``config.json`` when a setting is None (TOML has no null)."""
    return write_run_config(config, directory / CONFIGS[0 if toml_representable(config) else 1])


def plant_settings(spec: RunSpec, device: str, threads: int | None) -> dict:
    """The rig settings of a spec on this machine: FFT backend for the device, FFT threads."""
    plant = dict(spec.plant)
    if spec.scenario == "beam":
        if device == "cuda":
            plant.setdefault("backend", "torch-cuda")
        if threads is not None:
            plant["fft_threads"] = threads
    return plant


def machine() -> dict:
    """Where a run ran (for the results table)."""
    import torch

    return {
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def phase_windows(trace: Trace, time_step_s: float) -> list[dict]:
    """Consecutive phases of a trace: name, [start_s, end_s), frames and mean J."""
    out: list[dict] = []
    if trace.metric.size == 0:
        return out
    change = np.flatnonzero(np.diff(trace.phase.astype(np.int64))) + 1
    bounds = [0, *change.tolist(), trace.metric.size]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        out.append({
            "name": trace.phase_names[int(trace.phase[a])],
            "start_s": float(trace.time_s[a]),
            "end_s": float(trace.time_s[b - 1] + time_step_s),
            "frames": int(b - a),
            "mean_metric": float(np.mean(trace.metric[a:b], dtype=np.float64)),
        })
    return out


def _time_text(t: float, step: float) -> str:
    return f"t={t:.1f} s" if step >= 0.01 else f"t={t * 1e3:.1f} ms"


@dataclass
class _Run:
    """What one run built before its loop, and what its results are made of."""

    spec: RunSpec
    directory: Path
    device: str
    threads: int | None
    rig: object
    description: RigDescription
    settings: dict
    config_path: Path
    inner: object
    controller: ExperimentController
    fitted: dict | None


class _FrameObserver:
    """Each exchange of a run: the recording (every ``record_every``-th frame, phase switches, all commands), the
    trace, and the progress (a sweep's bar through ``on_progress``, else this run's own)."""

    def __init__(self, run: _Run, recording: RunRecording, builder: TraceBuilder, bar,
                 on_progress: Callable[[str, int, int, str], None] | None) -> None:
        self.spec, self.controller = run.spec, run.controller
        self.recording, self.builder, self.bar, self.on_progress = recording, builder, bar, on_progress
        self.step_s = run.description.time_step_s
        self.phase = self.controller.phase
        self.recorded: str | None = None
        self.since = 0
        self.first = True

    def __call__(self, frame, command) -> None:
        spec, recording = self.spec, self.recording
        if self.first:
            first = self.controller.first_action
            recording.command(Command(seq=1, frame_seq=0, control=first.control, kind=first.kind,
                                      publish_time_ns=self.controller.first_action_ns))
            self.first = False
        phase = self.phase
        switched = phase != self.recorded
        if frame.seq % spec.record_every == 0 or frame.seq == 1 or switched or frame.seq == spec.exchanges:
            recording.frame(frame)
        recording.command(command)
        if not frame.flags & FrameFlag.PROBE:
            self.builder.add(frame, phase)
        if switched:
            recording.phase(frame.sim_time_s, phase, frame.seq)
            self.recorded = phase
        # The phase a frame belongs to is the controller's phase when it arrives (as ControllerCore counts it).
        self.phase = self.controller.phase
        self.since += 1
        if self.since >= PROGRESS_EVERY:
            self._progress(frame)

    def _progress(self, frame) -> None:
        self.bar.update(self.since)
        self.since = 0
        builder = self.builder
        recent = builder.metric[max(builder.count - PROGRESS_EVERY, 0):builder.count]
        text = f"{_time_text(frame.sim_time_s, self.step_s)} J={float(np.mean(recent)):.3f} {self.phase}"
        if self.on_progress is not None:
            self.on_progress(self.spec.name, frame.seq, self.spec.exchanges, text)
        else:
            self.bar.set_postfix_str(text, refresh=False)

    def close(self) -> None:
        self.bar.update(self.since)
        self.bar.close()


def run_spec(
    spec: RunSpec,
    runs_dir: Path,
    *,
    device: str = "cpu",
    threads: int | None = None,
    progress: bool = True,
    on_progress: Callable[[str, int, int, str], None] | None = None,
) -> RunResult:
    """Run ``spec`` (or load it, if finished before) into ``runs_dir / spec.name``.

    ``threads``: torch threads (default 1) and, when given, the beam's FFT threads (default: its config's 2).
    Progress goes to ``on_progress(name, exchanges done, exchanges, text)`` every PROGRESS_EVERY exchanges when
    given (a sweep's bar), else to this run's own bar on stderr when ``progress``.
    """
    from tqdm import tqdm

    from powerbeam.loop import run_inprocess

    directory = Path(runs_dir) / spec.name
    done = finished(directory, spec)
    if done is not None:
        return RunResult(spec, done, directory, skipped=True)
    run, config = _prepare(spec, Path(runs_dir), directory, device, threads)
    experiment = {"spec": spec.to_json(), "controller_settings": run.settings, "device": device, "threads": threads}
    recording = RunRecording(directory / RECORDING, run.description, config.model_dump(mode="json"), experiment)
    builder = TraceBuilder(run.description, spec.steps)
    bar = tqdm(total=spec.exchanges, unit="exch", desc=f"{spec.experiment}/{spec.name}", leave=True,
               dynamic_ncols=True, mininterval=1.0, disable=not progress or on_progress is not None)
    observer = _FrameObserver(run, recording, builder, bar, on_progress)
    started = datetime.now(UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    try:
        loop = run_inprocess(run.rig, run.controller, spec.exchanges, on_frame=observer)
    finally:
        observer.close()
        recorded = recording.close()
    wall = time.perf_counter() - t0
    summary = _results(run, builder.build(), loop.summary, recorded, {"wall_s": wall, "started": started})
    write_json(directory / SUMMARY, summary)
    return RunResult(spec, summary, directory)


def _prepare(spec: RunSpec, runs_dir: Path, directory: Path, device: str,
             threads: int | None) -> tuple[_Run, RunConfig]:
    """The run's folder emptied, its rig, controller (fitted to its teacher, or given another run's network) and
    config (written there)."""
    from controller.registry import build_controller

    directory.mkdir(parents=True, exist_ok=True)
    for stale in (SUMMARY, TRACE, RECORDING, DIAGNOSTICS, NETWORK, *CONFIGS):
        (directory / stale).unlink(missing_ok=True)
    import torch

    # One torch thread unless asked: the AI networks are small, and intra-op threads spinning beside the
    # FFTW threads and the recorder's writer made a fast-beam AI exchange 4x slower on 2 cores.
    torch.set_num_threads(threads or 1)

    # The run is built from the RunConfig it writes: the config.toml beside the results is what ran.
    config = as_run_config(spec, plant_settings(spec, device, threads), resolve_settings(spec, device))
    config_path = write_config(config, directory)
    rig = config.plant_config(TransportConfig()).build_rig()
    description = rig.describe()
    settings = config.controller.overrides()
    inner = build_controller(config.controller.name.value, description, settings, seed=config.seed)
    fitted = fit_to_teacher(spec, inner, description, runs_dir, directory) if spec.teacher else None
    if spec.network_from is not None:
        # The trained network of another run (the transfer experiment), copied beside this run's config.
        shutil.copyfile(runs_dir / spec.network_from / NETWORK, directory / NETWORK)
        inner.load_weights(directory / NETWORK)
    run = _Run(spec, directory, device, threads, rig, description, settings, config_path, inner,
               ExperimentController(inner), fitted)
    return run, config


def _results(run: _Run, trace: Trace, loop: dict, recorded: dict, timing: dict) -> dict:
    """The run's files beside its recording (network, trace, diagnostics) and its summary."""
    spec, directory, inner, step_s = run.spec, run.directory, run.inner, run.description.time_step_s
    learned = spec.depends_on is None and controller_info(spec.controller).learns and spec.iterating_steps > 0
    if learned:
        inner.save(directory / NETWORK)  # the trained network, beside the run's config (AIController.load)
    trace.save(directory / TRACE)
    phases = phase_windows(trace, step_s)
    status = {k: float(v) for k, v in run.controller.status().items()}
    report = getattr(inner, "diagnostics_report", lambda: None)()
    if report is not None:
        write_json(directory / DIAGNOSTICS, report)
    if hasattr(inner, "parameter_count"):
        status["parameters"] = float(inner.parameter_count())
    summary = {
        "spec": spec.to_json(),
        "controller_settings": run.settings,
        "exchanges": loop["exchanges"],
        "steps": int(trace.metric.size),
        "time_step_s": step_s,
        "simulated_s": float(trace.time_s[-1] + step_s) if trace.metric.size else 0.0,
        "mean_metric": float(np.mean(trace.metric, dtype=np.float64)) if trace.metric.size else float("nan"),
        "final_metric": float(trace.metric[-1]) if trace.metric.size else float("nan"),
        "phases": phases,
        "switch_s": phases[1]["start_s"] if len(phases) > 1 else None,
        "updates": loop["updates"],
        "controller_status": status,
        "wall_s": timing["wall_s"],
        "loop_wall_s": loop["wall_s"],
        "exchanges_per_s": loop["exchanges_per_s"],
        "seconds_per_exchange": loop["wall_s"] / max(loop["exchanges"], 1),
        "device": run.device,
        "fft_threads": getattr(getattr(run.rig, "config", None), "fft_threads", None),
        "machine": machine(),
        "started": timing["started"],
        "recording": {"file": RECORDING, "messages": recorded["messages"], "bytes": recorded["bytes"],
                      "dropped": recorded["dropped"], "errors": recorded["errors"],
                      "frames_every": spec.record_every},
        "files": {"recording": RECORDING, "trace": TRACE, "config": run.config_path.name},
    }
    if report is not None:
        summary["diagnostics"] = report["summary"]
        summary["files"]["diagnostics"] = DIAGNOSTICS
    if run.fitted is not None:
        summary["supervised"] = run.fitted
    if run.fitted is not None or learned or spec.network_from is not None:
        summary["files"]["network"] = NETWORK
    return summary
