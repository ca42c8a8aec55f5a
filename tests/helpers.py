"""Test helpers: start services as child processes on loopback, and tap a rig's traffic."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import zenoh

from powerbeam.processes import Child, powerbeam_argv
from protocol import keys
from protocol.messages import ChannelSpec, Geometry, ImageSpec, RigDescription, TimingMode
from protocol.session import TransportConfig, loopback

ENTRY = powerbeam_argv()
"""How every test starts ``powerbeam``: this interpreter, the installed package (powerbeam.processes)."""


def service(name: str, tmp: Path, *args: str) -> Child:
    """A child process running ``powerbeam <args>`` with its output in tmp/<name>.log."""
    child = Child(name, ENTRY + list(args), tmp / f"{name}.log")
    child.start()
    return child


class Tap:
    """A test's own Zenoh session that records every frame and command of a rig.

    It declares the liveliness token ``alive/tap`` so a controller started with
    ``--wait-for tap`` does not begin before the tap listens.
    """

    def __init__(self, rig: str, connect: list[int], listen: int | None = None) -> None:
        transport = TransportConfig(
            listen=(loopback(listen),) if listen else (), connect=tuple(loopback(p) for p in connect)
        )
        self.session = transport.open()
        self.frames: list[bytes] = []
        self.commands: list[bytes] = []
        self._lock = threading.Lock()
        self._subs = [
            self.session.declare_subscriber(keys.frame(rig), lambda s: self._add(self.frames, s)),
            self.session.declare_subscriber(keys.command(rig), lambda s: self._add(self.commands, s)),
        ]
        self.token = self.session.liveliness().declare_token(keys.alive(rig, "tap"))

    def _add(self, store: list[bytes], sample: zenoh.Sample) -> None:
        with self._lock:
            store.append(sample.payload.to_bytes())

    def ready(self, rig: str, node: str = "plant", timeout_s: float = 30.0) -> None:
        """Wait until ``node`` answers a status query: it has then registered the tap's subscriptions."""
        wait_answering(self.session, rig, node, timeout_s)

    def wait_frames(self, n: int, timeout_s: float = 30.0) -> None:
        """Wait until ``n`` frames came; AssertionError if they did not within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while len(self.frames) < n:
            if time.monotonic() > deadline:
                raise AssertionError(f"{len(self.frames)} of {n} frames within {timeout_s} s")
            time.sleep(0.01)

    def close(self) -> None:
        self.token.undeclare()
        for s in self._subs:
            s.undeclare()
        self.session.close()


def wait_answering(session: zenoh.Session, rig: str, node: str = "plant", timeout_s: float = 30.0) -> None:
    """Wait until ``node`` answers a status query from ``session``. Its declarations reach a session in order,
    so ``session`` then knows the node's subscribers too: a put before that can find no subscriber, and Zenoh
    drops it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.get(keys.status(rig, node), timeout=0.5)):
            return
        time.sleep(0.05)
    raise AssertionError(f"{node} of rig {rig} never answered")


def wait_listening(child: Child, port: int, timeout_s: float = 30.0) -> None:
    """Block until ``child`` accepts TCP connections on loopback ``port`` (a router before its clients: a
    Zenoh client whose router is not listening yet fails at once, by Zenoh's design)."""
    import socket

    deadline = time.monotonic() + timeout_s
    while True:
        child.check_running()
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{child.name} is not listening on port {port} after {timeout_s:g} s") from None
            time.sleep(0.05)


def wait_exit(child: Child, timeout_s: float = 60.0) -> int:
    deadline = time.monotonic() + timeout_s
    while child.poll() is None:
        if time.monotonic() > deadline:
            child.stop()
            raise AssertionError(f"{child.name} did not exit within {timeout_s} s:\n{child.log_path.read_text()}")
        time.sleep(0.02)
    return child.poll()


def assert_one_line(stderr: str, text: str) -> None:
    """A user error as the CLI must report it: one ``powerbeam:``/``Error:`` line naming ``text``, no traceback."""
    assert "Traceback" not in stderr
    assert text in stderr
    assert len([ln for ln in stderr.splitlines() if ln.strip().startswith(("powerbeam:", "Error:"))]) == 1


def descendants() -> list[psutil.Process]:
    """Live child processes of the test process, except multiprocessing's resource tracker.

    The tracker, once a library starts it (a multiprocessing pool or shared memory), lives by design until the
    interpreter exits: it is not a leaked service.
    """
    out = []
    for child in psutil.Process().children(recursive=True):
        try:
            if "multiprocessing.resource_tracker" in " ".join(child.cmdline()):
                continue
        except psutil.Error:
            continue
        out.append(child)
    return out


def recorded_phase_means(path: str | Path) -> dict[str, float]:
    """Mean metric per phase, from a recording's frames alone: frames answering MEASURE probes excluded, each
    frame in the phase whose switch (``/phase`` with its ``frame_seq``) it follows. Independent of the summary
    code: it reads the MCAP the way a user's own script would."""
    import json

    import numpy as np

    from protocol.codec import decode_frame, decode_rig_description
    from protocol.messages import FrameFlag
    from recorder.reading import RecordingScan

    channels, frames, switches = None, [], []
    for msg in RecordingScan(path).messages():
        leaf = msg.topic.rsplit("/", 1)[-1]
        if leaf == "info":
            channels = decode_rig_description(msg.data).num_channels
        elif leaf == "frame":
            frame = decode_frame(msg.data, channels=channels)
            if not frame.flags & FrameFlag.PROBE:
                frames.append((frame.seq, frame.metric))
        elif leaf == "phase":
            p = json.loads(msg.data)
            switches.append((p["frame_seq"], p["phase"]))
    switches.sort()
    values: dict[str, list[float]] = {}
    for seq, metric in frames:
        phase = "run"
        for start, name in switches:
            if seq >= start:
                phase = name
        values.setdefault(phase, []).append(metric)
    return {name: float(np.mean(v, dtype=np.float64)) for name, v in values.items()}


class ServedRig:
    """A rig behind the real PlantService, served in a thread of the test process (so a test can monkeypatch
    the plant); ``close()`` stops it and re-raises anything the service raised."""

    def __init__(self, rig, rig_name: str, port: int, **config) -> None:
        from plant.service import PlantService, PlantServiceConfig

        self.rig = rig
        self.service = PlantService(self.rig, PlantServiceConfig(
            rig=rig_name, transport=TransportConfig(listen=(loopback(port),)), **config))
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._serve, name=f"{rig_name}-plant", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            self.service.run()
        except BaseException as exc:  # reported by close(), not lost in the thread
            self.errors.append(exc)

    def close(self, expect_errors: bool = False) -> None:
        """Stop and join; the service must not have raised unless ``expect_errors`` (a planted defect)."""
        self.service.request_stop()
        self.thread.join(30)
        assert not self.thread.is_alive()
        assert expect_errors or not self.errors, self.errors


class ServedMopa(ServedRig):
    """The example MOPA driver served by :class:`ServedRig`."""

    def __init__(self, rig_name: str, port: int, settings: dict | None = None, **config) -> None:
        from plant.drivers import load_driver

        super().__init__(load_driver("plant.drivers.example_mopa:ExampleMopaRig", rig_name=rig_name,
                                     settings={"seed": 3, **(settings or {})}), rig_name, port, **config)


# --- rig descriptions shared by several test modules ------------------------------------

PITCH = 0.06
SUBAPERTURE_D = 0.06


def hex19() -> np.ndarray:
    """Centres of 19 subapertures on a hexagonal grid of 60 mm spacing (centre, ring of 6, ring of 12)."""
    a1 = PITCH * np.array([1.0, 0.0])
    a2 = PITCH * np.array([0.5, math.sqrt(3) / 2])
    pts = [i * a1 + j * a2 for i in range(-2, 3) for j in range(-2, 3) if max(abs(i), abs(j), abs(i + j)) <= 2]
    return np.array(pts)


def hex_description(controls_per_subaperture: int = 3) -> RigDescription:
    centres = hex19()
    radius = float(np.max(np.hypot(centres[:, 0], centres[:, 1]))) + SUBAPERTURE_D / 2
    n = len(centres)
    names = [f"piston_{i:02d}" for i in range(n)]
    if controls_per_subaperture == 3:
        names += [f"tilt_x_{i:02d}" for i in range(n)] + [f"tilt_y_{i:02d}" for i in range(n)]
    return RigDescription(
        rig="hex19",
        scenario="beam",
        channels=tuple(ChannelSpec(name, "rad", -1e3, 1e3) for name in names),
        image=ImageSpec(16, 16, 0.01, -0.08, -0.08),
        time_step_s=5e-5,
        timing_mode=TimingMode.LOCKSTEP,
        geometry=Geometry(
            subaperture_x_m=tuple(centres[:, 0]),
            subaperture_y_m=tuple(centres[:, 1]),
            subaperture_diameter_m=SUBAPERTURE_D,
            controls_per_subaperture=controls_per_subaperture,
            aperture_diameter_m=2 * radius,
            wavelength_m=1.064e-6,
            distance_m=5000.0,
        ),
    )


def make_description() -> RigDescription:
    return RigDescription(
        rig="lab1", scenario="beam",
        channels=tuple(ChannelSpec(f"piston_{i:02d}", "rad", -10.0, 10.0, 0.0, 0.5) for i in range(19)),
        image=ImageSpec(256, 256, 7.8125e-4, -0.0996, -0.0996), time_step_s=5e-5, timing_mode=TimingMode.FREERUN,
        frame_period_s=1e-3,
        geometry=Geometry((0.0, 0.06), (0.0, 0.0), 0.06, 0.027, 1.064e-6, 5000.0, 1, 0.3),
        metric="smooth_strehl", config_json='{"a": 1}', software="powerbeam test", state="running", seed=9,
    )
