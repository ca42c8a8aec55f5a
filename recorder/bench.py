"""Recorder capacity against the raw MCAP writer, measured in the same run.

For each message size (a PVA frame, a command) and compression, two numbers:
the bare ``mcap.writer.Writer.add_message`` loop (the floor of what Python
MCAP writing costs), and the sustained rate of :class:`RecordingWriter`
fed from another thread as fast as it accepts (overload policy ``block``, so
zero loss is required and checked), including header parsing, previews and
periodic chunk flushes.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from protocol.codec import encode_command, encode_frame
from protocol.messages import Command, CommandKind, Frame
from recorder.reading import RecordingScan
from recorder.writer import COMPRESSIONS, RecordingWriter, WriterConfig


def sample_payloads(kind: str, count: int = 32, seed: int = 0) -> tuple[str, list[bytes]]:
    """Distinct realistic payloads: speckle-like PVA frames (256x256, K=57) or K=57 commands."""
    rng = np.random.default_rng(seed)
    if kind == "frame":
        out = []
        yy, xx = np.mgrid[-128:128, -128:128] / 40.0
        envelope = np.exp(-(xx**2 + yy**2))
        for i in range(count):
            speckle = rng.exponential(1.0, (256, 256)) * envelope  # fully developed speckle under a beam
            out.append(encode_frame(Frame(seq=i + 1, command_seq=i + 1, sim_time_s=i * 5e-5, metric=0.5,
                                          image=speckle.astype(np.float32), control=rng.standard_normal(57),
                                          pixel_pitch_m=7.8e-4, publish_time_ns=time.time_ns())))
        return "powerbeam/bench/frame", out
    if kind == "command":
        return "powerbeam/bench/command", [
            encode_command(Command(seq=i + 1, frame_seq=i, control=rng.standard_normal(57), kind=CommandKind.APPLY,
                                   publish_time_ns=time.time_ns()))
            for i in range(count)
        ]
    raise ValueError(f"unknown message kind {kind!r}")


def raw_writer_rate(payloads: list[bytes], compression: str, duration_s: float, folder: Path) -> dict:
    path = folder / f"raw_{compression}.mcap"
    n = nbytes = 0
    with open(path, "wb") as fh:
        w = Writer(fh, compression=COMPRESSIONS[compression], chunk_size=4 * 1024 * 1024)
        w.start()
        cid = w.register_channel("bench", "protobuf", w.register_schema("bench", "protobuf", b""))
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < duration_s:
            for p in payloads:
                w.add_message(cid, log_time=n, publish_time=n, data=p, sequence=n)
                n += 1
                nbytes += len(p)
        w.finish()
        elapsed = time.perf_counter() - t0
    size = path.stat().st_size
    path.unlink()
    return {"messages_per_s": n / elapsed, "mb_per_s": nbytes / elapsed / 1e6, "file_ratio": size / max(nbytes, 1)}


def recorder_rate(topic: str, payloads: list[bytes], compression: str, duration_s: float, folder: Path) -> dict:
    path = folder / f"rec_{compression}.mcap"
    writer = RecordingWriter(path, WriterConfig(compression=compression, overload="block"))
    sent = nbytes = 0
    stop = threading.Event()

    def produce() -> None:
        nonlocal sent, nbytes
        while not stop.is_set():
            for p in payloads:
                writer.submit(topic, p, time.time_ns())
                sent += 1
                nbytes += len(p)

    t0 = time.perf_counter()
    producer = threading.Thread(target=produce)
    producer.start()
    time.sleep(duration_s)
    stop.set()
    producer.join()
    summary = writer.close()  # includes draining the queue: the rate is end to end
    elapsed = time.perf_counter() - t0
    written = sum(1 for m in RecordingScan(path).messages([topic]))
    path.unlink()
    return {
        "messages_per_s": written / elapsed,
        "mb_per_s": nbytes / elapsed / 1e6,
        "sent": sent,
        "written": written,
        "dropped": summary["dropped"],
        "zero_loss": written == sent and summary["dropped"] == 0,
    }


def bench_recorder(duration_s: float = 2.0, compressions: tuple[str, ...] = ("zstd", "lz4", "none"),
                   kinds: tuple[str, ...] = ("frame", "command"), progress=None) -> dict:
    """Per message kind and compression: raw writer rate, recorder rate, their ratio, and loss."""
    results = {}
    with tempfile.TemporaryDirectory(prefix="powerbeam-bench-") as tmp:
        folder = Path(tmp)
        for kind in kinds:
            topic, payloads = sample_payloads(kind)
            for comp in compressions:
                if progress:
                    progress(f"recorder {kind} {comp}")
                raw = raw_writer_rate(payloads, comp, duration_s, folder)
                rec = recorder_rate(topic, payloads, comp, duration_s, folder)
                results[f"{kind}_{comp}"] = {
                    "kind": kind, "compression": comp, "payload_bytes": int(np.mean([len(p) for p in payloads])),
                    "raw": raw, "recorder": rec, "ratio": rec["messages_per_s"] / raw["messages_per_s"],
                }
    return {"cases": results, "cpu_count": os.cpu_count(), "duration_s": duration_s}
