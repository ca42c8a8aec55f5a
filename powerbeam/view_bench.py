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
rig's machine would be; the bench process's own CPU per second of loop (the launcher's waiting in every arm,
the client's reading on top of it in ``reader``) is reported for each arm.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from websockets.exceptions import ConnectionClosed

from powerbeam.config import RunConfig, parse_run_config
from powerbeam.launcher import launch
from powerbeam.processes import free_port
from powerbeam.view_client import ViewClient
from protocol import powerbeam_pb2 as pb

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
              "recorder": {"path": str(workdir / f"{arm}.mcap"), "enabled": record}}
    if arm != "off":
        values["view"] = {"enabled": True, "listen": f"127.0.0.1:{port}"}
    config: RunConfig = parse_run_config(values, "bench view")
    got: dict = {"stop": threading.Event()}
    threads: list[threading.Thread] = []

    def on_start(_children) -> None:
        if arm in ("reader", "stalled"):
            threads.append(_client(f"ws://127.0.0.1:{port}", arm == "stalled", got))

    cpu_at_start = time.process_time()
    summary = launch(config, on_start=on_start)
    got["stop"].set()
    for thread in threads:
        thread.join(30)
    bench_cpu_s = time.process_time() - cpu_at_start
    for path in workdir.glob(f"{arm}*.mcap"):
        path.unlink()
    loop_s = summary["exchanges"] / summary["exchanges_per_s"]
    out = {"exchanges": summary["exchanges"], "loop_s": loop_s, "bench_cpu_s": bench_cpu_s}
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
               "per_round": [x["exchanges"] / x["loop_s"] for x in results],
               "bench_cpu_per_loop_s": sum(x["bench_cpu_s"] for x in results) / loop_s}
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
        line += f"  bench process CPU {row['bench_cpu_per_loop_s']:.3f} s per loop s"
        if arm != "off":
            line += (f", bridge CPU {row['view_cpu_per_loop_s']:.3f} s per loop s, {row['frames_served']} frames "
                     f"and {row['images']} images sent")
            if row["problems"]:
                line += f"  PROBLEMS: {'; '.join(row['problems'])}"
        lines.append(line)
    return "\n".join(lines)


# --- within one run: the client watching and not, window by window -------------------------------------------


def _janitor(record_dir: Path, stop: threading.Event) -> threading.Thread:
    """Removes the recorder's finished parts once a second until ``stop``: a 96 s run at 260 MB/s writes tens of
    GB, and the disk must not fill whatever the client does."""

    def run() -> None:
        while not stop.wait(1.0):
            for part in sorted(record_dir.glob("alt_*.mcap"))[:-1]:  # finished; the newest is being written
                part.unlink(missing_ok=True)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _watcher(url: str, window_s: float, log: dict) -> threading.Thread:
    """The client of the alternating bench: always subscribed to the plant's status (one small message a second:
    the exchange counter the windows are measured by), and to the layout's channels in every other window, read
    as they come."""
    plant_status = "powerbeam/sim/status/plant"
    topics = [f"powerbeam/sim/{t}" for t in LAYOUT_TOPICS]

    def run() -> None:
        try:
            with ViewClient(url, connect_timeout_s=60) as client:
                client.wait_for(topics[:2] + [plant_status], 60)
                client.subscribe([plant_status])
                watching, next_toggle = False, time.monotonic() + window_s
                while not log["stop"].is_set():
                    for m in client.collect(0.1):
                        if m.topic == plant_status:
                            status = pb.Status.FromString(m.data)
                            log["status"].append((status.publish_time_ns, status.counters["frames_published"]))
                    if time.monotonic() >= next_toggle:
                        watching = not watching
                        (client.subscribe if watching else client.unsubscribe)(
                            [t for t in topics if t in client.channels])
                        log["toggles"].append((time.time_ns(), watching))
                        next_toggle += window_s
        except ConnectionClosed:  # the run ended and the view with it
            pass
        except Exception as exc:  # reported beside the loop's summary
            log["error"] = repr(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _windows(status: list[tuple[int, int]], toggles: list[tuple[int, bool]], settle_s: float) -> list[dict]:
    """The exchanges and seconds of each window between toggles, from the plant's status intervals that lie
    wholly inside one window, ``settle_s`` after its toggle (the view's feeds follow a subscription within
    0.2 s). The windows before the first toggle (start-up) and after the last (the loop's end) are left out."""
    out = [{"watching": w, "frames": 0, "seconds": 0.0} for _, w in toggles[:-1]]
    starts = [t for t, _ in toggles]
    settle_ns = int(settle_s * 1e9)
    for (t0, f0), (t1, f1) in zip(status, status[1:], strict=False):
        i = int(np.searchsorted(starts, t0, side="right")) - 1
        if i < 0 or i + 1 >= len(starts) or t0 < starts[i] + settle_ns or t1 > starts[i + 1]:
            continue
        out[i]["frames"] += f1 - f0
        out[i]["seconds"] += (t1 - t0) / 1e9
    return [w for w in out if w["seconds"] > 0]


def bench_view_alternating(duration_s: float = 96.0, window_s: float = 6.0, seed: int = 0, record: bool = True,
                           settle_s: float = 0.5) -> dict:
    """One ``powerbeam run --view`` of ``duration_s`` whose client watches the layout's channels in every other
    ``window_s`` window: the loop's exchanges/s while watched against while not, in the same run (the machine's
    drift, seconds to minutes on this VM, cancels between neighbouring windows). Not watched, the view serves
    status only: what ``idle`` costs against no view at all is the interleaved bench's."""
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="powerbeam-bench-view-") as tmp:
        values = {"seed": seed, "controller": {"exchanges": 0, "duration_s": duration_s},
                  "recorder": {"path": str(Path(tmp) / "alt.mcap"), "enabled": record,
                               "writer": {"rotate_bytes": 256_000_000}},
                  "view": {"enabled": True, "listen": f"127.0.0.1:{port}"}}
        log: dict = {"stop": threading.Event(), "status": [], "toggles": []}
        threads: list[threading.Thread] = []
        url = f"ws://127.0.0.1:{port}"
        threads.append(_janitor(Path(tmp), log["stop"]))
        summary = launch(parse_run_config(values, "bench view"),
                         on_start=lambda _c: threads.append(_watcher(url, window_s, log)))
        log["stop"].set()
        for thread in threads:
            thread.join(30)
    windows = _windows(log["status"], log["toggles"], settle_s)
    rates = [w["frames"] / w["seconds"] for w in windows]
    on = [w for w in windows if w["watching"]]
    off = [w for w in windows if not w["watching"]]
    # Each watched window against the mean of its unwatched neighbours (a window without a clean interval is
    # left out of ``windows``, so a neighbour in the list may be watched too: it is not a floor).
    paired = []
    for i, w in enumerate(windows):
        floor = [rates[j] for j in (i - 1, i + 1) if 0 <= j < len(windows) and not windows[j]["watching"]]
        if w["watching"] and floor:
            paired.append(rates[i] / np.mean(floor))

    def pooled(ws: list[dict]) -> float:
        return sum(w["frames"] for w in ws) / max(sum(w["seconds"] for w in ws), 1e-9)

    view = summary.get("view") or {}
    loop_s = summary["exchanges"] / summary["exchanges_per_s"]
    return {"duration_s": duration_s, "window_s": window_s, "record": record, "exchanges": summary["exchanges"],
            "windows_watched": len(on), "windows_not": len(off),
            "watched_per_s": pooled(on), "not_watched_per_s": pooled(off),
            "ratio": pooled(on) / max(pooled(off), 1e-9),
            "paired_median": float(np.median(paired)) if paired else float("nan"),
            "paired_quartiles": [float(q) for q in np.percentile(paired, [25, 75])] if paired else [],
            "view_cpu_per_loop_s": view.get("cpu_s", 0.0) / loop_s,
            "images": view.get("images", 0), "problems": [p for p in (view.get("failed"), log.get("error")) if p]}


def format_alternating(r: dict) -> str:
    lines = [f"live view cost within one {r['duration_s']:g} s run (tracking, SPGD, recorder "
             f"{'on' if r['record'] else 'off'}): a client watching the layout's channels every other "
             f"{r['window_s']:g} s window",
             f"  watched     {r['watched_per_s']:7.0f} exchanges/s over {r['windows_watched']} windows",
             f"  not watched {r['not_watched_per_s']:7.0f} exchanges/s over {r['windows_not']} windows",
             f"  ratio {r['ratio']:.3f}; per watched window against its neighbours: median {r['paired_median']:.3f}"
             + (f", quartiles {r['paired_quartiles'][0]:.3f}..{r['paired_quartiles'][1]:.3f}"
                if r["paired_quartiles"] else ""),
             f"  bridge CPU {r['view_cpu_per_loop_s']:.3f} s per loop s, {r['images']} images sent"]
    if r["problems"]:
        lines.append(f"  PROBLEMS: {'; '.join(r['problems'])}")
    return "\n".join(lines)
