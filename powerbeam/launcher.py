"""``powerbeam run``: plant, controller (and recorder) as separate OS processes.

The launcher picks free loopback ports (outside the kernel's ephemeral range:
:func:`free_ports`), hands every service its configuration (powerbeam.config.RunConfig's
per-service model) as a file, starts it as a child process in Zenoh peer mode with
explicit endpoints and multicast scouting off, lets the controller gate the loop on the
liveliness of the others, waits for the controller's summary, stops the rest cleanly,
and reports any child that failed by name with the last line it printed.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from powerbeam.config import RunConfig
from protocol.errors import UserError
from protocol.session import TransportConfig


class LaunchError(UserError, RuntimeError):
    """A child process failed; the message names it and says why."""


EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
LISTEN_PORTS = range(10000, 65536)
"""Where listen ports are drawn from, less the kernel's ephemeral range."""


def _ephemeral_range() -> range:
    try:
        low, high = (int(v) for v in EPHEMERAL_RANGE.read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999  # Linux's default
    return range(low, high + 1)


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_ports(count: int, taken: set[int] | None = None) -> list[int]:
    """``count`` distinct loopback TCP ports, free now, outside the kernel's ephemeral port range.

    A port from ``bind(0)`` is an ephemeral one, and the kernel gives those out as the local end of outgoing
    connections too: between the pick and the service's bind, the controller's connection to the plant (or any
    other on this machine) may get it, and the listen fails with "Address already in use". Outside that range
    only an explicit bind can take a port. ``taken`` (updated) holds ports already handed out.
    """
    taken = set() if taken is None else taken
    ephemeral = _ephemeral_range()
    candidates = [p for p in LISTEN_PORTS if p not in ephemeral and p not in taken]
    start = random.SystemRandom().randrange(len(candidates)) if candidates else 0  # two launches rarely collide
    out: list[int] = []
    for port in candidates[start:] + candidates[:start]:
        if len(out) == count:
            break
        if _bindable(port):
            taken.add(port)
            out.append(port)
    if len(out) < count:
        raise LaunchError(f"no free loopback port outside the ephemeral range {ephemeral.start}-{ephemeral.stop - 1}")
    return out


def free_port() -> int:
    """One port of :func:`free_ports`."""
    return free_ports(1)[0]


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


def powerbeam_argv() -> list[str]:
    """How a child process starts the ``powerbeam`` command: this interpreter, the installed package."""
    return [sys.executable, "-m", "powerbeam.cli"]


def launch(config: RunConfig, *, workdir: str | None = None, on_start=None) -> dict:
    """Run plant, controller (and recorder) of ``config`` as child processes; return the controller's summary.

    Each child gets its service's frozen model as a JSON file in ``workdir`` (``plant.json``,
    ``controller.json``, ``recorder.json``: ``powerbeam plant --config plant.json``), next to its log.
    Raises :class:`LaunchError` if a child fails or the run exceeds ``config.timeout_s``. Without a
    ``workdir`` they go to a temporary folder that is removed after a successful run and kept, named in the
    error, after a failed one (``summary["logs"]`` names ``workdir`` when one was given).
    """
    tmp = Path(workdir or tempfile.mkdtemp(prefix="powerbeam-run-"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        summary = _launch(config, tmp, on_start)
    except LaunchError as exc:
        if workdir is None:
            raise LaunchError(f"{exc} (logs in {tmp})") from None
        raise
    if workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        summary["logs"] = str(tmp)
    return summary


def _launch(config: RunConfig, tmp: Path, on_start) -> dict:
    plant_ep, controller_ep, recorder_ep = (f"tcp/127.0.0.1:{port}" for port in free_ports(3))
    summary_path = tmp / "summary.json"
    recording_path = tmp / "recording.json"
    record = config.recorder.enabled

    def transport(listen: str, *connect: str) -> TransportConfig:
        return TransportConfig(listen=(listen,), connect=connect, config_file=config.zenoh_config,
                               threads=config.zenoh_threads)

    models = {"plant": config.plant_config(transport(plant_ep)),
              "controller": config.controller_config(transport(controller_ep, plant_ep), str(summary_path),
                                                     wait_for=("recorder",) if record else ())}
    if record:
        models["recorder"] = config.recorder_config(transport(recorder_ep, plant_ep, controller_ep),
                                                    str(recording_path), expect=("plant", "controller"))
    children = []
    for name, model in models.items():
        path = tmp / f"{name}.json"
        path.write_text(model.model_dump_json(indent=2))
        argv = powerbeam_argv() + [name if name != "recorder" else "record", "--config", str(path),
                                   "--parent-pid", str(os.getpid())]
        children.append(Child(name, argv + (["--quiet"] if name == "controller" else []), tmp / f"{name}.log"))
    controller = next(c for c in children if c.name == "controller")
    try:
        for child in children:
            child.start()
        if on_start:
            on_start(children)
        deadline = time.monotonic() + config.timeout_s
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
                raise LaunchError(f"run did not finish within {config.timeout_s:g} s")
            time.sleep(0.05)
    finally:
        # Controller first (it may still be publishing), then the plant, the recorder last (it drains).
        for child in sorted(children, key=lambda c: ["controller", "plant", "recorder"].index(c.name)):
            child.stop(timeout_s=10.0 if child.name == "recorder" else 5.0)
    summary = json.loads(summary_path.read_text())
    if record:
        recorder = next(c for c in children if c.name == "recorder")
        if recorder.poll() != 0 or not recording_path.exists():
            raise LaunchError(f"recorder failed (exit {recorder.poll()}): {recorder.last_words() or 'no output'}")
        summary["recording"] = json.loads(recording_path.read_text())
    return summary
