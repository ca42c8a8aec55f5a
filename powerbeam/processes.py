"""Child processes of the application: free loopback ports, one child, and a group started and stopped together.

Every place that starts powerbeam's services as processes uses this module: the launcher (``powerbeam
run``), the benches (latency, watchdog, lab), the soak and the tests. A :class:`ProcessGroup` starts its
children with their output in log files, waits for one to finish or for a condition while checking that
the others are still running (a child that died is a :class:`LaunchError` naming it and its last line),
and stops them all in a given order when the block ends, whatever happened.
"""

from __future__ import annotations

import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from protocol.errors import UserError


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


def bind_error(port: int, host: str = "127.0.0.1", reuse: bool = False) -> OSError | None:
    """Why a TCP listener cannot bind ``host:port`` now (None: it can). ``reuse``: with SO_REUSEADDR, as servers
    that rebind a port still in TIME_WAIT set it."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        if reuse:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc
    return None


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
        if bind_error(port) is None:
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
    optional: bool = False
    """A child whose exit does not stop the group (the live view: the loop goes on without it)."""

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

    def lines(self) -> list[str]:
        """The non-empty lines of the child's log so far."""
        try:
            return [ln.strip() for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return []

    def last_words(self) -> str:
        lines = self.lines()
        return lines[-1] if lines else ""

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


class ProcessGroup:
    """Children started together, stopped together (in ``stop_order``, by name, then the rest newest first).

    ``with ProcessGroup(workdir) as group: plant = group.powerbeam("plant", "plant", "--listen", ...)``;
    ``group.wait_for(controller, 60)`` waits for it to exit 0 while the others keep running.
    """

    def __init__(self, workdir: Path | str, stop_order: Iterable[str] = (),
                 stop_timeouts: dict[str, float] | None = None) -> None:
        self.workdir = Path(workdir)
        self.stop_order = tuple(stop_order)
        self.stop_timeouts = dict(stop_timeouts or {})
        self.children: list[Child] = []

    def __enter__(self) -> ProcessGroup:
        self.workdir.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self, name: str, argv: list[str], optional: bool = False) -> Child:
        """Start ``argv`` as child ``name``, its output in ``<workdir>/<name>.log``; an ``optional`` child may
        exit while the others go on."""
        child = Child(name, list(argv), self.workdir / f"{name}.log", optional=optional)
        self.children.append(child)
        child.start()
        return child

    def powerbeam(self, name: str, *args: str, optional: bool = False) -> Child:
        """Start ``powerbeam ARGS`` (this interpreter, the installed package) as child ``name``."""
        return self.start(name, powerbeam_argv() + list(args), optional)

    def check_running(self, *, but: Child | None = None) -> None:
        for child in self.children:
            if child is not but and not child.optional:
                child.check_running()

    def wait_for(self, main: Child, timeout_s: float) -> None:
        """Until ``main`` exits 0; a LaunchError if it fails, if another child exits first, or after
        ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (code := main.poll()) is None:
            self.check_running(but=main)
            if time.monotonic() > deadline:
                raise LaunchError(f"{main.name} did not finish within {timeout_s:g} s")
            time.sleep(0.05)
        if code != 0:
            raise LaunchError(f"{main.name} failed (exit {code}): {main.last_words() or 'no output'}")

    def wait_until(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Until ``condition()`` holds, every child running; a LaunchError ``<what> within <timeout> s`` else."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            self.check_running()
            if time.monotonic() > deadline:
                raise LaunchError(f"{what} within {timeout_s:g} s")
            time.sleep(0.01)

    def wait_ready(self, child: Child, timeout_s: float = 30.0, word: str = "ready") -> str:
        """Until ``child`` printed a line starting with ``word``; that line's rest (e.g. its address)."""
        found: list[str] = []

        def ready() -> bool:
            found[:] = [ln for ln in child.lines() if ln.startswith(word)]
            return bool(found)

        self.wait_until(ready, timeout_s, f"{child.name} did not say {word!r}")
        return found[0][len(word):].strip()

    def stop(self) -> None:
        """Stop every child: those named in ``stop_order`` first, in that order, then the others newest first."""
        ordered = [c for name in self.stop_order for c in self.children if c.name == name]
        ordered += [c for c in reversed(self.children) if c not in ordered]
        for child in ordered:
            child.stop(self.stop_timeouts.get(child.name, 5.0))
