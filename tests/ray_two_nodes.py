"""A tiny figure 8 sweep on a two-node Ray cluster, one node killed mid-sweep (run by tests/test_sweep.py).

Runs inside the test's own network namespace (``unshare --net``), where ``lo`` is the only
interface: the head and the worker node are ``ray start ... --block`` processes, each in its own
process group (ended by group id); the sweep is ``powerbeam experiment fig8 --ray-address``.
Prints one JSON line: the experiment's exit code, its summary's cluster record and what happened.
Usage: python3 ray_two_nodes.py OUT_DIR
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import ray

from powerbeam.experiments.ray_engine import bring_up_loopback

PORT = 6390
RAY = [sys.executable, "-m", "ray.scripts.scripts"]
# Ray's GCS marks a node dead after failed health checks, by default about 30 s after it went: longer than
# the rest of this sweep on a fast machine, which then ended with the killed node still listed alive.
# Checked every second, three failures: a few seconds (and a raylet answers them from a C++ thread, so a
# loaded machine does not fail them).
HEALTH_CHECK = json.dumps({"health_check_period_ms": 1000, "health_check_timeout_ms": 1000,
                           "health_check_failure_threshold": 3})
NODE = ["--num-cpus", "1", "--object-store-memory", str(80 * 1024 * 1024), "--disable-usage-stats", "--block"]


def start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([*RAY, "start", *args, *NODE], stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def wait_for_nodes(count: int, deadline: float) -> None:
    """Until ``count`` nodes are alive, asked as a driver of this process (a fresh ``ray.init`` per question
    would cost an interpreter and Ray's import each time)."""
    while not ray.is_initialized():
        try:
            ray.init(address=f"127.0.0.1:{PORT}", logging_level=logging.ERROR)
        except ConnectionError:
            if time.monotonic() > deadline:
                raise RuntimeError("the head node did not come up") from None
            time.sleep(0.5)
    while sum(n["Alive"] for n in ray.nodes()) < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"fewer than {count} nodes came up")
        time.sleep(0.2)


def end(child: subprocess.Popen) -> None:
    try:
        os.killpg(child.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    child.wait(timeout=30)


def failing_run(runs_dir: Path) -> dict:
    """Two runs on the (now one-node) cluster, one with a setting its controller rejects: that one is reported by
    name with its last line, the other finishes."""
    from dataclasses import replace

    from powerbeam.experiments.definitions import runs
    from powerbeam.experiments.sweep import Engine, run_all

    good = runs("fig6", "tiny", 1)[0]
    bad = replace(good, name=good.name + "-broken", settings={**good.settings, "no_such_setting": 1})
    swept = run_all([good, bad], runs_dir, engine=Engine("ray", 0, f"127.0.0.1:{PORT}"), progress=False)
    return {"finished": sorted(swept.results), "failures": [[f.name, f.message] for f in swept.failures],
            "good": good.name, "bad": bad.name}


def main(out: Path) -> dict:
    bring_up_loopback()
    out.mkdir(parents=True, exist_ok=True)
    head = start(["--head", "--port", str(PORT), "--include-dashboard", "false", "--system-config", HEALTH_CHECK],
                 out / "head.log")
    worker = None
    try:
        deadline = time.monotonic() + 90
        wait_for_nodes(1, deadline)
        worker = start(["--address", f"127.0.0.1:{PORT}"], out / "worker.log")
        wait_for_nodes(2, deadline)
        ray.shutdown()  # the sweep is a driver of its own; this process drives the failing pair below
        results = out / "results"
        sweep = subprocess.Popen([sys.executable, "-m", "powerbeam", "experiment", "fig8", "--preset", "tiny",
                                  "--out", str(results), "--ray-address", f"127.0.0.1:{PORT}", "--no-progress"],
                                 stdout=(out / "sweep.log").open("wb"), stderr=subprocess.STDOUT)
        runs = results / "tiny" / "fig8" / "runs"
        killed_after = None
        while sweep.poll() is None:
            done = len(list(runs.glob("*/summary.json"))) if runs.is_dir() else 0
            if killed_after is None and done >= 2:
                end(worker)  # mid-sweep: runs are in flight on both nodes
                killed_after = done
            time.sleep(0.05)
        summary_path = results / "tiny" / "fig8" / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        return {"exit_code": sweep.returncode, "killed_after_runs": killed_after,
                "cluster": summary.get("cluster"), "runs": summary.get("runs", {}),
                "log": (out / "sweep.log").read_text()[-2000:], "failing": failing_run(out / "failing")}
    finally:
        if worker is not None:
            end(worker)
        end(head)
        # `ray start` notes its cluster for later `ray.init()` calls; killed, it cannot remove the note itself.
        note = Path("/tmp/ray/ray_current_cluster")
        if note.is_file() and note.read_text().startswith(f"127.0.0.1:{PORT}"):
            note.unlink()


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
