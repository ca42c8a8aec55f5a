"""``powerbeam bench view``: what the live view costs a running loop, in one run.

Each round runs the same ``powerbeam run`` (lockstep tracking loop, SPGD, recorder on unless ``--no-record``, one
seed) once per arm, interleaved so drift in the machine's load hits every arm alike:

- ``off``: no view (the floor);
- ``idle``: ``--view`` and no client (the view then subscribes to no frame and no command: its status only);
- ``reader``: ``--view`` and one client subscribed to the layout's channels (frames, previews, the controller's
  status) that reads everything;
- ``stalled``: ``--view`` and one client that subscribes to frames and previews and never reads.

Reported per arm: the loop's exchanges/s pooled over the rounds (exchanges over loop seconds), its ratio to
``off`` and the median over rounds of its ratio to the same round's ``off``; for the view arms, the bridge's
CPU seconds per second of loop (its CPU from ready to stop, over the loop's duration) and what it sent. The
clients run in this process, on the same cores: their cost is in the ratio too, as a Foxglove app on the
rig's machine would be.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from powerbeam.config import RunConfig, parse_run_config
from powerbeam.launcher import launch
from powerbeam.processes import free_port
from powerbeam.view_client import ViewClient

ARMS = ("off", "idle", "reader", "stalled")
LAYOUT_TOPICS = ("frame", "preview/pva", "status/controller")
"""What docs/foxglove/powerbeam-layout.json's panels subscribe to (Foxglove subscribes to what its panels show)."""


def _client(url: str, stalled: bool, got: dict) -> threading.Thread:
    def run() -> None:
        try:
            with ViewClient(url, connect_timeout_s=60, max_queue=1 if stalled else 16) as client:
                topics = [f"powerbeam/sim/{t}" for t in (LAYOUT_TOPICS[:2] if stalled else LAYOUT_TOPICS)]
                client.wait_for(topics[:2], 60)
                client.subscribe([t for t in topics if t in client.channels])
                if stalled:
                    client.ws.close_timeout = 0.1
                    got["stop"].wait()
                else:
                    got["received"] = len(client.collect(600))
        except Exception as exc:  # the run's summary reports the loop; a client failure is reported beside it
            got["error"] = repr(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _round(arm: str, exchanges: int, seed: int, workdir: Path, record: bool) -> dict:
    port = free_port()
    values = {"seed": seed, "controller": {"exchanges": exchanges},
              "recorder": {"out": str(workdir / f"{arm}.mcap"), "enabled": record}}
    if arm != "off":
        values["view"] = {"enabled": True, "listen": f"127.0.0.1:{port}"}
    config: RunConfig = parse_run_config(values, "bench view")
    got: dict = {"stop": threading.Event()}
    threads: list[threading.Thread] = []

    def on_start(_children) -> None:
        if arm in ("reader", "stalled"):
            threads.append(_client(f"ws://127.0.0.1:{port}", arm == "stalled", got))

    summary = launch(config, on_start=on_start)
    got["stop"].set()
    for thread in threads:
        thread.join(30)
    for path in workdir.glob(f"{arm}*.mcap"):
        path.unlink()
    loop_s = summary["exchanges"] / summary["exchanges_per_s"]
    out = {"exchanges": summary["exchanges"], "loop_s": loop_s}
    view = summary.get("view")
    if view:
        out.update(view_cpu_s=view.get("cpu_s", 0.0), frames=view.get("frames", 0), images=view.get("images", 0),
                   served=view.get("frames_served", 0), failed=view.get("failed"), client_error=got.get("error"),
                   received=got.get("received"))
    return out


def bench_view(rounds: int = 5, exchanges: int = 5000, seed: int = 0, record: bool = True,
               progress: Callable[[str], None] | None = None) -> dict:
    """The loop's exchanges/s with and without the live view (and a reading or stalled client), interleaved;
    ``record``: with the recorder, as ``powerbeam run`` has it (its disk writes make the rounds noisier)."""
    per_arm: dict[str, list[dict]] = {arm: [] for arm in ARMS}
    with tempfile.TemporaryDirectory(prefix="powerbeam-bench-view-") as tmp:
        for r in range(rounds):
            for arm in ARMS:
                if progress:
                    progress(f"round {r + 1}/{rounds}: {arm}")
                per_arm[arm].append(_round(arm, exchanges, seed, Path(tmp), record))
    out: dict = {"rounds": rounds, "exchanges": exchanges, "record": record, "arms": {}}
    for arm, results in per_arm.items():
        loop_s = sum(x["loop_s"] for x in results)
        row = {"exchanges_per_s": sum(x["exchanges"] for x in results) / loop_s,
               "per_round": [x["exchanges"] / x["loop_s"] for x in results]}
        if arm != "off":
            row.update(view_cpu_per_loop_s=sum(x["view_cpu_s"] for x in results) / loop_s,
                       images=sum(x["images"] for x in results), frames_served=sum(x["served"] for x in results),
                       problems=[p for x in results for p in (x["failed"], x["client_error"]) if p])
        out["arms"][arm] = row
    floor = out["arms"]["off"]
    for row in out["arms"].values():
        row["ratio_to_off"] = row["exchanges_per_s"] / floor["exchanges_per_s"]
        # Each round's arm against the same round's floor: the machine's drift between rounds cancels.
        row["paired_ratio_median"] = float(np.median(np.array(row["per_round"]) / np.array(floor["per_round"])))
    return out


def format_view(r: dict) -> str:
    lines = [f"live view cost: {r['rounds']} interleaved rounds of a {r['exchanges']}-exchange lockstep run "
             f"(tracking, SPGD, recorder {'on' if r['record'] else 'off'})"]
    for arm, row in r["arms"].items():
        line = (f"  {arm:8s} {row['exchanges_per_s']:7.0f} exchanges/s  ratio {row['ratio_to_off']:.3f} (paired "
                f"median {row['paired_ratio_median']:.3f})")
        if arm != "off":
            line += (f"  bridge CPU {row['view_cpu_per_loop_s']:.3f} s per loop s, {row['frames_served']} frames "
                     f"and {row['images']} images sent")
            if row["problems"]:
                line += f"  PROBLEMS: {'; '.join(row['problems'])}"
        lines.append(line)
    return "\n".join(lines)
