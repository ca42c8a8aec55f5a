"""``powerbeam run``: plant, controller (and recorder) as separate OS processes.

The launcher picks free loopback ports, starts every service as a child process
in Zenoh peer mode with explicit endpoints and multicast scouting off, lets the
controller gate the loop on the liveliness of the others, waits for the
controller's summary, stops the rest cleanly, and reports any child that
failed by name with the last line it printed.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.errors import UserError


class LaunchError(UserError, RuntimeError):
    """A child process failed; the message names it and says why."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "wb")
        self.process = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        log.close()

    def poll(self) -> int | None:
        return self.process.poll() if self.process else None

    def check_running(self) -> None:
        """Raise :class:`LaunchError` (naming the child and its last line) if it has exited."""
        code = self.poll()
        if code is not None:
            raise LaunchError(f"{self.name} exited early (exit {code}): {self.last_words() or 'no output'}")

    def last_words(self) -> str:
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM (the services stop cleanly on it), then SIGKILL if it does not exit in time."""
        p = self.process
        if p is None or p.poll() is not None:
            return
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@dataclass
class RunSpec:
    """What ``powerbeam run`` starts."""

    scenario: str = "tracking"
    preset: str | None = None
    controller: str = "spgd"
    iterations: int = 3000
    seed: int = 0
    mode: str = "lockstep"
    frame_rate_hz: float = 1000.0
    budget_us: float | None = None
    rig: str = "sim"
    plant_settings: list[str] = field(default_factory=list)
    controller_settings: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    timeout_s: float = 600.0
    record: bool = True
    out: str = "run.mcap"
    compression: str = "none"
    """Chunk compression of the recording; ``none`` keeps up with the fastest loop (docs/benchmarks.md)."""
    rotate_mb: float | None = None
    extra_controller_args: list[str] = field(default_factory=list)

    def run_config(self) -> dict:
        """What is stored in the recording's run_config metadata."""
        return {k: v for k, v in self.__dict__.items() if k not in ("extra_controller_args", "timeout_s")}


def powerbeam_argv() -> list[str]:
    """How a child process starts the ``powerbeam`` command: this interpreter, the installed package."""
    return [sys.executable, "-m", "powerbeam.cli"]


def launch(spec: RunSpec, *, workdir: str | None = None, on_start=None) -> dict:
    """Run plant and controller as child processes and return the controller's summary.

    Raises :class:`LaunchError` if a child fails or the run exceeds ``timeout_s``.
    """
    tmp = Path(workdir or tempfile.mkdtemp(prefix="powerbeam-run-"))
    tmp.mkdir(parents=True, exist_ok=True)
    plant_ep, controller_ep, recorder_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    summary_path = tmp / "summary.json"
    recording_path = tmp / "recording.json"
    common = ["--rig", spec.rig, "--parent-pid", str(os.getpid())]
    if spec.zenoh_config:
        common += ["--zenoh-config", spec.zenoh_config]

    plant_argv = powerbeam_argv() + ["plant", *common, "--listen", plant_ep, "--scenario", spec.scenario,
                             "--seed", str(spec.seed), "--mode", spec.mode, "--frame-rate", str(spec.frame_rate_hz)]
    if spec.preset:
        plant_argv += ["--preset", spec.preset]
    for s in spec.plant_settings:
        plant_argv += ["--set", s]
    controller_argv = powerbeam_argv() + ["controller", *common, "--listen", controller_ep, "--connect", plant_ep,
                                  "--controller", spec.controller, "--iterations", str(spec.iterations),
                                  "--seed", str(spec.seed), "--summary", str(summary_path), "--quiet"]
    if spec.budget_us is not None:
        controller_argv += ["--budget-us", str(spec.budget_us)]
    for s in spec.controller_settings:
        controller_argv += ["--set", s]
    controller_argv += spec.extra_controller_args

    children = [Child("plant", plant_argv, tmp / "plant.log")]
    if spec.record:
        recorder_argv = powerbeam_argv() + ["record", *common, "--listen", recorder_ep, "--connect", plant_ep,
                                    "--connect", controller_ep, "--expect", "plant", "--expect", "controller",
                                    "--out", spec.out, "--compression",
                                    spec.compression, "--summary", str(recording_path),
                                    "--run-config", json.dumps(spec.run_config())]
        if spec.rotate_mb:
            recorder_argv += ["--rotate-mb", str(spec.rotate_mb)]
        children.append(Child("recorder", recorder_argv, tmp / "recorder.log"))
        controller_argv += ["--wait-for", "recorder"]
    controller = Child("controller", controller_argv, tmp / "controller.log")
    children.append(controller)
    try:
        for child in children:
            child.start()
        if on_start:
            on_start(children)
        deadline = time.monotonic() + spec.timeout_s
        while True:
            code = controller.poll()
            if code is not None:
                if code != 0:
                    raise LaunchError(f"controller failed (exit {code}): {controller.last_words() or 'no output'}")
                break
            for child in children:
                if child is not controller:
                    child.check_running()
            if time.monotonic() > deadline:
                raise LaunchError(f"run did not finish within {spec.timeout_s:g} s (see logs in {tmp})")
            time.sleep(0.05)
    finally:
        # Controller first (it may still be publishing), then the plant, the recorder last (it drains).
        for child in sorted(children, key=lambda c: ["controller", "plant", "recorder"].index(c.name)):
            child.stop(timeout_s=10.0 if child.name == "recorder" else 5.0)
    summary = json.loads(summary_path.read_text())
    if spec.record:
        recorder = next(c for c in children if c.name == "recorder")
        if recorder.poll() != 0 or not recording_path.exists():
            raise LaunchError(f"recorder failed (exit {recorder.poll()}): {recorder.last_words() or 'no output'}")
        summary["recording"] = json.loads(recording_path.read_text())
    summary["logs"] = str(tmp)
    return summary
