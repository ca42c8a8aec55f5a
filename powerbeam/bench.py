"""``powerbeam bench latency``: the HIL loop beside the raw Zenoh ping-pong, in one run.

Cases, each as separate processes on loopback with the services' session
configuration and QoS:

- ``raw``: ping-pong with exactly the payload sizes of a command and a frame;
- ``loop_null``: plant <-> controller in lockstep, tracking rig, ``none`` controller;
- ``loop_spgd``: the same with SPGD;
- ``freerun``: the plant at a fixed frame rate with SPGD: command age at
  application and the fraction of frames answered within the budget.

Ratios are loop over raw. The lockstep cases are interleaved in ``rounds`` (raw, null,
SPGD, raw, null, SPGD, ...: each round runs every case for ``duration / rounds``) and
pooled, so drift in the machine's load hits every case alike; raw and loop measure the
same span (command handed to Zenoh -> frame sample received) with the same work on the
wire (a fresh frame-sized buffer each exchange).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from powerbeam.processes import ProcessGroup, free_port, free_ports
from protocol.codec import encode_command, encode_frame_parts
from protocol.latency import latency_summary
from protocol.messages import Command, Frame
from protocol.session import WaitConfig, ZenohThreads

CASE_KEYS = ("rtt_p50_us", "rtt_p90_us", "rtt_p99_us", "rtt_p999_us", "rtt_max_us", "rtt_mean_us", "jitter_us",
             "exchanges_per_s", "overruns", "exchanges")


def payload_sizes(scenario: str = "tracking", preset: str | None = None) -> tuple[int, int, int]:
    """(command bytes, frame bytes, frame head bytes) of the scenario's rig, as encoded on the wire (the head:
    the frame sample's attachment, docs/protocol.md)."""
    from plant.scenarios import make_rig

    desc = make_rig(scenario, preset=preset).describe()
    k = desc.num_channels
    frame = Frame(seq=1, command_seq=1, sim_time_s=0.0, metric=0.5,
                  image=np.zeros((desc.image.height, desc.image.width), np.float32), control=np.zeros(k),
                  pixel_pitch_m=desc.image.pixel_pitch_m, publish_time_ns=time.time_ns())
    command = Command(seq=1, frame_seq=1, control=np.zeros(k), publish_time_ns=time.time_ns())
    # a head of a running loop's size: every field set, numbers a few thousand exchanges in
    head = encode_frame_parts(dataclasses.replace(frame, seq=5000, command_seq=5000, sim_time_s=250.0, flags=4,
                                                  control=np.full(k, 0.5)))[1]
    return len(encode_command(command)), len(encode_frame_parts(frame)[0]), len(head)


def child_args(wait: WaitConfig, side: int, threads: ZenohThreads = ZenohThreads.SHARED) -> list[str]:
    """Command-line flags of ``wait`` and Zenoh's ``threads`` for a child: the responder (pong, plant: side 0)
    gets the first pinned CPU, the initiator (ping, controller: side 1) the second."""
    args = ["--spin-us", f"{wait.spin_us:g}", "--zenoh-threads", ZenohThreads(threads).value]
    if wait.cpus:
        args += ["--cpu", str(wait.cpus[side % len(wait.cpus)])]
    return args


def _raw_case(tmp: Path, duration_s: float, sizes: tuple[int, int, int], rig: str,
              wait: WaitConfig, threads: ZenohThreads) -> tuple[dict, list[float]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp / "raw.json"
    with ProcessGroup(tmp) as group:
        group.powerbeam("pong", "bench", "pong", "--rig", rig, "--listen", ep, "--bytes", str(sizes[1]),
                        "--head-bytes", str(sizes[2]), *child_args(wait, 0, threads))
        ping = group.powerbeam("ping", "bench", "ping", "--rig", rig, "--connect", ep, "--bytes", str(sizes[0]),
                               "--duration", str(duration_s), "--out", str(out), *child_args(wait, 1, threads))
        group.wait_for(ping, duration_s + 60)
    data = json.loads(out.read_text())
    return data["summary"], data["rtt_us"]


def _loop_case(tmp: Path, name: str, controller: str, duration_s: float, rig: str, budget_us: float,
               mode: str = "lockstep", frame_rate: float = 1000.0,
               wait: WaitConfig | None = None,
               threads: ZenohThreads = ZenohThreads.SHARED) -> tuple[dict, list[float], dict]:
    wait = wait or WaitConfig()
    plant_ep, ctrl_ep = (f"tcp/127.0.0.1:{port}" for port in free_ports(2))
    summary, samples, plant_summary = tmp / f"{name}.json", tmp / f"{name}_rtt.json", tmp / f"{name}_plant.json"
    with ProcessGroup(tmp, stop_order=(f"{name}_controller", f"{name}_plant")) as group:
        group.powerbeam(f"{name}_plant", "plant", "--rig", rig, "--listen", plant_ep, "--mode", mode,
                        "--frame-rate", str(frame_rate), "--budget-us", str(budget_us),
                        "--summary", str(plant_summary), *child_args(wait, 0, threads))
        ctrl = group.powerbeam(
            f"{name}_controller", "controller", "--rig", rig, "--listen", ctrl_ep, "--connect", plant_ep,
            "--controller", controller, "--exchanges", "0", "--duration", str(duration_s), "--warmup", "200",
            "--budget-us", str(budget_us), "--summary", str(summary), "--samples", str(samples), "--quiet",
            *child_args(wait, 1, threads))
        group.wait_for(ctrl, duration_s + 60)
    return (json.loads(summary.read_text()), json.loads(samples.read_text())["rtt_us"],
            json.loads(plant_summary.read_text()) if plant_summary.exists() else {})


def _pooled(parts: list[tuple[dict, list[float]]]) -> dict:
    """One case's figures from its rounds: percentiles of the pooled samples, exchanges over summed wall."""
    us = np.concatenate([np.asarray(s, dtype=np.float64) for _, s in parts])
    out = latency_summary(us * 1e3)
    exchanges = sum(int(p["exchanges"]) for p, _ in parts)
    wall = sum(p["exchanges"] / p["exchanges_per_s"] for p, _ in parts if p["exchanges_per_s"])
    out.update(exchanges=exchanges, exchanges_per_s=exchanges / wall if wall else 0.0,
               overruns=None if parts[0][0]["overruns"] is None else sum(int(p["overruns"]) for p, _ in parts),
               frames_from_head=sum(int(p.get("frames_from_head", 0)) for p, _ in parts))
    return out


def breakdown(rows: list[dict], rtt_mean_us: float) -> dict | None:
    """Where a lockstep exchange's time goes (mean us per stage, the median over the rounds): the controller's
    and the plant's stages (controller.service.CONTROLLER_STAGES, plant.service.PLANT_STAGES) and the transport,
    the part of the RTT that neither side spends in its own code: RTT mean - controller put - plant stages. The
    exchange is the RTT plus the controller's stages before its put. None if no round has both sides' stages."""
    # A round too short to pass the controller's warm-up has no stages: the rounds that have both sides count.
    pairs = [(row["stages_us"], row["plant_stages_us"]) for row in rows
             if row.get("stages_us") and row.get("plant_stages_us")]
    if not pairs:
        return None
    controller, plant = [c for c, _ in pairs], [p for _, p in pairs]

    def medians(parts: list[dict]) -> dict[str, float]:
        return {k: float(np.median([p[k] for p in parts])) for k in parts[0]}

    ctl, pla = medians(controller), medians(plant)
    transport = rtt_mean_us - ctl["put"] - sum(pla.values())
    exchange = rtt_mean_us + sum(v for k, v in ctl.items() if k != "put")
    return {"controller_us": ctl, "plant_us": pla, "transport_us": transport, "rtt_mean_us": rtt_mean_us,
            "exchange_us": exchange}


def hot_exchange(controller: str = "spgd", exchanges: int = 3000, warmup: int = 300) -> dict[str, dict[str, float]]:
    """The per-exchange work of the lockstep loop run in one process with no transport, its caches hot: the
    same decode, rig, controller and encode calls as the services' stages (plant decode / compute / encode,
    controller parse / step / encode), mean us per exchange after ``warmup``. Beside the services' breakdown it
    says how much of their stage time is the code itself and how much is running it between Zenoh's threads
    and the other process on a shared machine."""
    from controller.core import ControllerCore, FrameAccounting
    from controller.registry import build_controller
    from plant.core import PlantCore
    from plant.scenarios import make_rig
    from protocol.codec import FrameDecoder, decode_command, decode_frame_head

    clock = time.perf_counter_ns
    with make_rig("tracking") as rig:
        plant = PlantCore(rig)
        desc = plant.description
        k, shape = desc.num_channels, desc.image_shape
        core = ControllerCore(build_controller(controller, desc), desc)
        pixels = core.controller.uses_image  # as the service: a frame's head, or its payload
        decode_frame = FrameDecoder()
        accounting = FrameAccounting()
        sums = np.zeros(6)
        payload = encode_command(core.start())
        for i in range(warmup + exchanges):
            t0 = clock()
            command = decode_command(payload, channels=k)
            t1 = clock()
            frame = plant.handle(command)
            t2 = clock()
            data, head = encode_frame_parts(frame)
            t3 = clock()
            frame = decode_frame(data, channels=k, image_shape=shape) if pixels else decode_frame_head(head, channels=k)
            accounting.observe(frame.seq, frame.publish_time_ns, time.time_ns(), 1 << 62)
            t4 = clock()
            command = core.on_frame(frame)
            t5 = clock()
            payload = encode_command(command)
            t6 = clock()
            if i >= warmup:
                sums += (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)
        frames = plant.frame_seq
    mean = sums / exchanges / 1e3
    return {"plant_us": dict(zip(("decode", "compute", "encode"), mean[:3].tolist(), strict=True)),
            "controller_us": dict(zip(("parse", "step", "encode"), mean[3:].tolist(), strict=True)),
            "exchanges": exchanges, "frames": frames}


LOOP_CASES = {"loop_null": "none", "loop_spgd": "spgd"}
"""The lockstep loop cases of :func:`bench_latency` and the controller each runs."""


def _add_per_exchange(case: dict, rows: list[dict], controller: str) -> None:
    """A loop case's per-exchange work, the median over the rounds: controller (frame in -> command out) and the
    plant's own (command in -> frame encoded); where the time goes; the same exchange hot in one process."""
    for key in ("compute_p50_us", "compute_p99_us", "plant_compute_p50_us", "plant_compute_p99_us"):
        values = [row[key] for row in rows if row.get(key) is not None]
        case[key] = float(np.median(values)) if values else None
    case["breakdown"] = breakdown(rows, case["rtt_mean_us"])
    case["hot"] = hot_exchange(controller)


def bench_latency(duration_s: float = 10.0, budget_us: float = 500.0, freerun_rate_hz: float = 500.0,
                  rig: str = "bench", progress: Callable[[str], None] | None = None,
                  keep_samples: bool = False, rounds: int = 3, wait: WaitConfig | None = None,
                  threads: ZenohThreads = ZenohThreads.SHARED) -> dict:
    """Run the lockstep cases interleaved in ``rounds`` (``duration_s`` each in all) and the free-run case
    for ``duration_s``; return figures and ratios (loop over raw). Every process of every case waits for its
    samples the same way (``wait``: block, or spin first; the responder pinned to its first CPU, the initiator
    to its second) and runs the same Zenoh ``threads``."""
    wait = wait or WaitConfig()
    say = progress or (lambda _msg: None)
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    sizes = payload_sizes()
    cases: dict[str, dict] = {}
    samples: dict[str, list[float]] = {}
    part = duration_s / rounds
    parts: dict[str, list[tuple[dict, list[float]]]] = {"raw": [], **{name: [] for name in LOOP_CASES}}
    extra: dict[str, list[dict]] = {name: [] for name in LOOP_CASES}
    reported: set[str | None] = set()  # the Zenoh threads each process says it ran
    with tempfile.TemporaryDirectory(prefix="powerbeam-bench-") as tmpdir:
        tmp = Path(tmpdir)
        for r in range(rounds):
            say(f"round {r + 1}/{rounds}: raw ping-pong ({sizes[0]} B -> {sizes[1]} B), {part:g} s")
            parts["raw"].append(_raw_case(tmp / f"r{r}", part, sizes, rig, wait, threads))
            for name, controller in LOOP_CASES.items():
                say(f"round {r + 1}/{rounds}: {name}: lockstep tracking loop, controller {controller}, {part:g} s")
                summary, rtt, plant = _loop_case(tmp / f"r{r}", name, controller, part, rig, budget_us, wait=wait,
                                                 threads=threads)
                parts[name].append((summary, rtt))
                reported.update((summary.get("zenoh_threads"), plant.get("zenoh_threads")))
                extra[name].append({**summary, **{k: plant.get(k) for k in ("plant_compute_p50_us",
                                                                          "plant_compute_p99_us")},
                                    "plant_stages_us": plant.get("stages_us")})
        for name, pieces in parts.items():
            cases[name] = _pooled(pieces)
            samples[name] = [x for _, s in pieces for x in s]
        for name, rows in extra.items():
            _add_per_exchange(cases[name], rows, LOOP_CASES[name])
        (tmp / "freerun").mkdir()
        say(f"freerun: plant at {freerun_rate_hz:g} Hz, SPGD, {duration_s:g} s")
        summary, samples["freerun"], plant = _loop_case(tmp / "freerun", "freerun", "spgd", duration_s, rig, budget_us,
                                                        mode="freerun", frame_rate=freerun_rate_hz, wait=wait,
                                                        threads=threads)
        freerun = {k: summary[k] for k in CASE_KEYS}
        freerun.update({k: plant.get(k) for k in ("command_age_p50_us", "command_age_p99_us",
                                                   "command_age_mean_frames", "command_age_max_frames",
                                                   "answered_in_budget_fraction", "frames")})
        freerun["frame_rate_hz"] = freerun_rate_hz
        reported.update((summary.get("zenoh_threads"), plant.get("zenoh_threads")))
        reported.update(piece.get("zenoh_threads") for piece, _ in parts["raw"])
    raw = cases["raw"]

    def ratios(case: dict) -> dict:
        return {"p50": case["rtt_p50_us"] / raw["rtt_p50_us"], "p99": case["rtt_p99_us"] / raw["rtt_p99_us"],
                "rate": case["exchanges_per_s"] / raw["exchanges_per_s"]}

    result = {
        "duration_s": duration_s,
        "rounds": rounds,
        "wait": {"spin_us": wait.spin_us, "cpus": list(wait.cpus), "strategy": wait.describe()},
        "zenoh_threads": ", ".join(sorted(t for t in reported if t)),
        "budget_us": budget_us,
        "payload_bytes": {"command": sizes[0], "frame": sizes[1], "frame_head": sizes[2]},
        "cases": cases,
        "ratios": ratios(cases["loop_spgd"]),
        "ratios_null": ratios(cases["loop_null"]),
        "goals": {"p50": 1.3, "p99": 2.0, "rate": 0.75},
        "freerun": freerun,
    }
    result["goals_met"] = {
        "p50": result["ratios"]["p50"] <= 1.3, "p99": result["ratios"]["p99"] <= 2.0,
        "rate": result["ratios"]["rate"] >= 0.75,
    }
    if keep_samples:
        result["samples_us"] = samples
    return result


def plot_latency(result: dict, path: str) -> None:
    """RTT histograms (log scale) of the baseline and the loops."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples_us"]
    everything = np.concatenate([np.asarray(v) for v in samples.values() if len(v)])
    bins = np.logspace(np.log10(max(everything.min(), 1.0)), np.log10(everything.max() * 1.01), 80)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in samples.items():
        if len(values):
            ax.hist(values, bins=bins, histtype="step", lw=1.2, label=f"{name} (p50 {np.median(values):.0f} us)")
    ax.set(xscale="log", yscale="log", xlabel="round-trip time, us", ylabel="count",
           title="powerbeam loop vs raw Zenoh ping-pong")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_spgd(k: int = 57, image: tuple[int, int] = (256, 256), seconds: float = 1.0) -> dict:
    """Cost of one SPGD exchange (``step`` on a frame) for K channels, and of the same with the frame decoded
    from its payload, and from its head (what the controller service decodes for SPGD, docs/protocol.md)."""
    from controller.spgd import SPGD
    from protocol.codec import FrameDecoder, decode_frame_head
    from protocol.messages import ChannelSpec, ImageSpec, RigDescription, TimingMode

    desc = RigDescription(rig="bench", scenario="beam",
                          channels=tuple(ChannelSpec(f"c{i}", "rad", -10, 10) for i in range(k)),
                          image=ImageSpec(image[1], image[0], 1e-3, 0.0, 0.0), time_step_s=1.0,
                          timing_mode=TimingMode.LOCKSTEP)
    spgd = SPGD()
    spgd.reset(desc)
    spgd.start()
    rng = np.random.default_rng(0)
    frame = Frame(seq=1, command_seq=1, sim_time_s=0.0, metric=0.5, image=rng.random(image, dtype=np.float32),
                  control=np.zeros(k), pixel_pitch_m=1e-3)
    payload, head = encode_frame_parts(frame)
    decode_frame = FrameDecoder()  # as the controller service: one per receiver

    def rate(fn) -> float:
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                fn()
            n += 100
        return (time.perf_counter() - t0) / n * 1e6

    step_us = rate(lambda: spgd.step(frame))
    with_decode_us = rate(lambda: spgd.step(decode_frame(payload, channels=k, image_shape=image)))
    with_head_us = rate(lambda: spgd.step(decode_frame_head(head, channels=k)))
    command = Command(seq=1, frame_seq=1, control=np.zeros(k))
    encode_us = rate(lambda: encode_command(command))
    return {"k": k, "step_us": step_us, "step_with_frame_decode_us": with_decode_us,
            "step_with_head_decode_us": with_head_us, "command_encode_us": encode_us,
            "exchanges_per_s_compute_bound": 1e6 / (with_head_us + encode_us)}
