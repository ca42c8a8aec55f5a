"""``powerbeam bench lab``: the LabRig over its fakes, each stage against its floor measured in the same run.

The fakes run as processes (``powerbeam fake camera``, ``powerbeam fake instrument``), so their work is
not on the measuring process's interpreter. Each case times the same span and the same work on both sides:

- camera, triggered round trip: TriggerSoftware -> the frame's pixels copied into numpy in the caller.
  Floor: Aravis alone, the caller popping the stream itself; driver: GenICamCamera (its acquisition
  thread, the frame handed over under a condition);
- SCPI write + acknowledgement of K values (``SOUR:VOLT:ALL ...;*OPC?`` -> ``1``). Floor: a plain TCP
  socket (TCP_NODELAY) sending the same bytes and reading the reply line; driver: ActuatorInstrument
  over pyvisa-py. The read-back query the same way;
- the lockstep exchange rate of SPGD in one process (plant.core + controller.core, no Zenoh) through the
  LabRig, beside the same loop on the emulated tracking rig, and the rate the LabRig's floors allow
  (one triggered frame + one write + one read-back per exchange);
- free run: frames/s of a 256x256 Mono16 camera at 1000 Hz and its camera -> host latency (the camera's
  timestamp to the host's arrival time: the fake shares the host's clock).
"""

from __future__ import annotations

import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.registry import build_controller
from plant.drivers.genicam import Acquisition, CameraSettings, GenICamCamera
from plant.drivers.lab import LabConfig, LabRig
from plant.drivers.scpi import ActuatorInstrument
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from powerbeam.processes import ProcessGroup, free_ports

CAMERA = "127.0.0.1"


def _percentiles(seconds: list[float]) -> dict[str, float]:
    us = np.asarray(seconds) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "n": int(us.size)}


def _fakes(group: ProcessGroup, channels: int) -> str:
    """Start both fakes; returns the instrument's VISA resource."""
    camera = group.powerbeam("fake-camera", "fake", "camera", "--address", CAMERA)
    instrument = group.powerbeam("fake-instrument", "fake", "instrument", "--port", str(free_ports(1)[0]),
                                 "--channels", str(channels))
    group.wait_ready(camera)
    return group.wait_ready(instrument)


def camera_round_trip(frames: int, width: int, height: int) -> dict:
    """Triggered frames: the driver against Aravis popping its own stream."""
    settings = CameraSettings(width=width, height=height)
    # Floor: the same camera settings and stream, no acquisition thread: this thread pops it.
    raw = GenICamCamera(CAMERA, settings)
    raw.open()
    cam = raw._camera
    stream = raw.new_stream()
    cam.start_acquisition()
    cam.software_trigger()  # the first buffer after a start can come back incomplete: not part of the timing
    stream.push_buffer(stream.timeout_pop_buffer(1_000_000))
    floor = []
    for _ in range(frames):
        t0 = time.perf_counter()
        cam.software_trigger()
        buffer = stream.timeout_pop_buffer(1_000_000)
        np.frombuffer(buffer.get_data(), dtype=np.uint16, count=width * height).reshape(height, width).copy()
        floor.append(time.perf_counter() - t0)
        stream.push_buffer(buffer)
    cam.stop_acquisition()
    del stream, cam
    raw.close()
    driver = GenICamCamera(CAMERA, settings)
    driver.open()
    driver.start()
    driver.check_delivers()
    times = []
    try:
        for _ in range(frames):
            t0 = time.perf_counter()
            before = driver.delivered
            driver.trigger()
            driver.next_frame(after=before)
            times.append(time.perf_counter() - t0)
    finally:
        driver.close()
    f, d = _percentiles(floor), _percentiles(times)
    return {"floor": f, "driver": d, "p50_ratio": d["p50_us"] / f["p50_us"], "p99_ratio": d["p99_us"] / f["p99_us"],
            "image": f"{width}x{height} Mono16"}


def scpi_write(resource: str, channels: int, writes: int) -> dict:
    """K values written and acknowledged: pyvisa-py against a plain socket; and the read-back query."""
    volts = np.linspace(-1.0, 1.0, channels)
    instrument = ActuatorInstrument(resource)
    instrument.open()
    a = instrument.profile.actuator
    message = a.write_all.format(values=a.separator.join(a.value_format.format(v) for v in volts))
    message += instrument.profile.common.join + instrument.profile.common.ack_query
    _, host, port, _ = resource.split("::")
    sock = socket.create_connection((host, int(port)))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    reader = sock.makefile("rb")
    floor, driver, readback = [], [], []
    try:
        for _ in range(writes):  # interleaved: the same load on both
            t0 = time.perf_counter()
            sock.sendall((message + "\n").encode())
            reader.readline()
            floor.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            instrument.write_volts(volts)
            driver.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            instrument.read_volts(channels)
            readback.append(time.perf_counter() - t0)
    finally:
        reader.close()
        sock.close()
        instrument.close()
    f, d = _percentiles(floor), _percentiles(driver)
    return {"channels": channels, "floor": f, "driver": d, "readback": _percentiles(readback),
            "p50_ratio": d["p50_us"] / f["p50_us"], "p99_ratio": d["p99_us"] / f["p99_us"]}


def _calibration(path: Path, channels: int, width: int, height: int) -> Path:
    rows = "".join(f'[[actuator.channels]]\nname = "piston_{i:02d}"\ngain_v_per_unit = 1.0\nmin = -3.0\nmax = 3.0\n'
                   for i in range(channels))
    path.write_text(f"[camera]\nwidth = {width}\nheight = {height}\n\n[actuator]\n{rows}\n[pva]\n"
                    f"region = [0, 0, {width}, {height}]\npixel_pitch_m = 1e-3\nbeta_m = 0.01\nreference = 1e9\n")
    return path


def lockstep_rates(resource: str, channels: int, exchanges: int, width: int, height: int, tmp: Path) -> dict:
    """SPGD in one process through the LabRig and through the emulated tracking rig."""
    rig = LabRig(LabConfig(camera=CAMERA, actuator=resource, calibration=str(_calibration(
        tmp / "bench.toml", channels, width, height))))
    rig.configure()
    lab = run_inprocess(rig, build_controller("spgd", rig.describe()), exchanges).summary
    emulated = make_rig("tracking", preset="fast")
    emulated.configure()
    emu = run_inprocess(emulated, build_controller("spgd", emulated.describe()), exchanges).summary
    return {"lab_exchanges_per_s": lab["exchanges_per_s"], "emulator_exchanges_per_s": emu["exchanges_per_s"],
            "exchanges": exchanges}


def freerun(seconds: float, width: int = 256, height: int = 256, rate_hz: float = 1000.0) -> dict:
    camera = GenICamCamera(CAMERA, CameraSettings(width=width, height=height, acquisition=Acquisition.FREERUN,
                                                  frame_rate_hz=rate_hz))
    camera.open()
    camera.start()
    latency = []
    t0 = time.perf_counter()
    try:
        while time.perf_counter() - t0 < seconds:
            f = camera.next_frame()
            latency.append((f.system_timestamp_ns - f.timestamp_ns) / 1e9)
        wall = time.perf_counter() - t0
        counts = camera.counter_snapshot()
    finally:
        camera.close()
    return {"frames_per_s": counts["camera_frames"] / wall, "asked_hz": rate_hz, "camera_to_host": _percentiles(
        latency), "counters": counts, "image": f"{width}x{height} Mono16"}


def bench_lab(frames: int = 500, writes: int = 1000, exchanges: int = 1000, channels: int = 57,
              freerun_s: float = 3.0, width: int = 256, height: int = 256) -> dict:
    """Start both fakes and run the four cases (module docstring); a dict of p50/p99s, ratios and rates.

    Args:
        frames: triggered frames timed on each side.
        writes: SCPI writes timed on each side (interleaved).
        exchanges: lockstep SPGD exchanges on each rig.
        channels: K, the actuator's channels.
        freerun_s: seconds of free run at 1000 Hz.
        width: image width, pixels.
        height: image height, pixels.
    """
    with tempfile.TemporaryDirectory() as tmp, ProcessGroup(Path(tmp) / "fakes") as group:
        resource = _fakes(group, channels)
        out = {"camera": camera_round_trip(frames, width, height), "scpi": scpi_write(resource, channels, writes)}
        out["lockstep"] = lockstep_rates(resource, channels, exchanges, width, height, Path(tmp))
        floor_s = (out["camera"]["floor"]["p50_us"] + out["scpi"]["floor"]["p50_us"] * 2) / 1e6
        out["lockstep"]["floors_allow_exchanges_per_s"] = 1.0 / floor_s
        out["freerun"] = freerun(freerun_s, width, height)
    return out


def format_lab(r: dict) -> str:
    c, s, lk, fr = r["camera"], r["scpi"], r["lockstep"], r["freerun"]
    return "\n".join([
        f"camera triggered round trip ({c['image']}): driver p50 {c['driver']['p50_us']:.0f} us, p99 "
        f"{c['driver']['p99_us']:.0f}; Aravis alone p50 {c['floor']['p50_us']:.0f}, p99 {c['floor']['p99_us']:.0f}; "
        f"ratio p50 {c['p50_ratio']:.2f}x, p99 {c['p99_ratio']:.2f}x",
        f"SCPI write + ack, K = {s['channels']}: pyvisa-py p50 {s['driver']['p50_us']:.0f} us, p99 "
        f"{s['driver']['p99_us']:.0f}; plain socket p50 {s['floor']['p50_us']:.0f}, p99 {s['floor']['p99_us']:.0f}; "
        f"ratio p50 {s['p50_ratio']:.2f}x, p99 {s['p99_ratio']:.2f}x; read-back p50 {s['readback']['p50_us']:.0f} us",
        f"lockstep SPGD in one process: LabRig {lk['lab_exchanges_per_s']:.0f} exchanges/s (its floors allow "
        f"{lk['floors_allow_exchanges_per_s']:.0f}), emulated tracking rig {lk['emulator_exchanges_per_s']:.0f}",
        f"free run ({fr['image']} asked {fr['asked_hz']:.0f} Hz): {fr['frames_per_s']:.0f} frames/s, camera -> host "
        f"p50 {fr['camera_to_host']['p50_us']:.0f} us, p99 {fr['camera_to_host']['p99_us']:.0f}; "
        f"incomplete {fr['counters']['camera_incomplete']}, lost {fr['counters']['camera_lost']}",
    ])
