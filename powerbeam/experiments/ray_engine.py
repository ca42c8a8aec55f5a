"""Runs of an experiment as Ray tasks: an embedded instance on this machine, or an existing cluster.

Imported only when a sweep uses Ray (powerbeam.experiments.sweep), so ``powerbeam run`` and the
rest of the package never pay Ray's import. Each run is one task that declares its resources
(``num_cpus`` = its threads, ``num_gpus`` = 1 with ``--device cuda``) and writes its outputs
(recording, trace, config, summary) into the results directory itself, which on a cluster is
shared storage: the driver only collects the summaries. A task whose worker or node dies is
retried (``max_retries``) on another node and starts its run again from the beginning, exactly as
a resumed sweep would; a run that raises is not retried and is reported by name.

Security: Ray's API is unauthenticated by default and Ray listens on every interface and
advertises the machine's address even when told 127.0.0.1. So the embedded instance runs, with
the sweep's driver, in a child process inside its own network namespace that has only ``lo``
(``unshare --net``; ``--map-root-user`` when not root): nothing outside this sweep can reach it,
and ``ray.nodes()`` reports 127.0.0.1. Where namespaces are not permitted it runs in this
process with Ray's token authentication on (``RAY_AUTH_MODE=token``) and says so. No dashboard,
no usage reporting. docs/security.md: how to run a cluster safely.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import pickle
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from powerbeam.experiments.runner import RunResult, run_spec
from powerbeam.experiments.spec import ExperimentError, RunSpec
from powerbeam.experiments.sweep import Engine, EngineKind, Failure, SweepBar, last_line, next_ready
from protocol.errors import UserError

MAX_RETRIES = 3
"""Retries of a run whose worker process or node died (a run's own exception is not retried)."""
OBJECT_STORE_BYTES = 128 * 1024 * 1024
"""The embedded instance's object store: a run returns its summary (kilobytes), its files go to disk."""
POLL_S = 1.0
"""How often the driver refreshes the progress bar while it waits for runs."""


@ray.remote(num_cpus=0)
class Progress:
    """Where running tasks report their progress; the driver reads it to draw the sweep's bar."""

    def __init__(self) -> None:
        self.running: dict[str, tuple[int, int, str]] = {}

    def report(self, name: str, done: int, total: int, text: str) -> None:
        self.running[name] = (done, total, text)

    def forget(self, name: str) -> None:
        self.running.pop(name, None)

    def snapshot(self) -> dict[str, tuple[int, int, str]]:
        return dict(self.running)


def _run_task(spec: RunSpec, runs_dir: str, device: str, threads: int, progress) -> tuple[RunResult, str]:
    """One run in a Ray worker: its files into ``runs_dir`` (shared storage); returns its result and node id."""
    def on_progress(name: str, done: int, total: int, text: str) -> None:
        progress.report.remote(name, done, total, text)

    result = run_spec(spec, Path(runs_dir), device=device, threads=threads, on_progress=on_progress)
    return result, ray.get_runtime_context().get_node_id()


run_task = ray.remote(_run_task)


PROBE_S = 5.0
"""How long a cluster address may take to accept a TCP connection (Ray itself keeps retrying for minutes)."""


def _probe(address: str) -> None:
    """ExperimentError at once when ``host:port`` does not accept connections (other forms go to Ray as they are)."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=PROBE_S).close()
    except OSError as exc:
        raise ExperimentError(f"no Ray cluster at {address}: {exc.strerror or exc} (start one with `ray start "
                              "--head`, or check --ray-address / RAY_ADDRESS)") from None


@contextlib.contextmanager
def _stderr_to(path: Path):
    """File descriptor 2 into ``path`` for the block (what C++ libraries write too); the file is removed when it
    holds nothing but the expected start-up notes."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "wb") as log:
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)
        if path.is_file() and _only_expected(path):
            path.unlink(missing_ok=True)


def _only_expected(path: Path) -> bool:
    """True when the start-up log is empty or holds nothing but Ray's note that it could not reach the internet."""
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return all("external connectivity" in line or "Set ray log level" in line for line in lines)


class RaySweep:
    """A connection to Ray for one experiment: started (embedded) or joined (``engine.address``) on entry, left on
    exit."""

    def __init__(self, engine: Engine, isolated: bool = False) -> None:
        self.engine = engine
        self.isolated = isolated
        """True inside the sweep's own loopback-only network namespace (the embedded instance's usual home)."""
        self.nodes_used: dict[str, int] = {}

    def __enter__(self) -> RaySweep:
        common = dict(logging_level=logging.WARNING, log_to_driver=False, namespace="powerbeam",
                      ignore_reinit_error=False)
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if self.engine.address is None and not self.isolated:
            os.environ["RAY_AUTH_MODE"] = "token"
        if self.engine.address is not None:
            _probe(self.engine.address)
        log = Path(tempfile.gettempdir()) / f"powerbeam-ray-init-{os.getpid()}.log"
        try:
            # Ray's core logs to the process's stderr while it starts (in the namespace: that it cannot reach the
            # internet to find its address); the sweep's bar owns stderr, so start-up chatter goes to a file.
            with _stderr_to(log):
                if self.engine.address is not None:
                    ray.init(address=self.engine.address, **common)
                else:
                    # "local": a new instance even where a `ray start` cluster is recorded in /tmp/ray.
                    ray.init(address="local", num_cpus=self.engine.workers * self.engine.threads,
                             num_gpus=None if self.engine.device == "cuda" else 0,
                             include_dashboard=False, _node_ip_address="127.0.0.1",
                             object_store_memory=OBJECT_STORE_BYTES, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {self.engine.address}" if self.engine.address else "a local Ray instance"
            raise ExperimentError(f"cannot start or join {where}: {last_line(exc)} (Ray's start-up log: {log})") \
                from None
        here = ray.get_runtime_context().get_node_id()
        # The progress actor lives on the driver's node, so a worker node's death cannot take it along.
        self.progress = Progress.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=here, soft=False)).remote()
        return self

    def __exit__(self, *exc) -> None:
        ray.shutdown()

    def slots(self) -> int:
        """Runs in flight at once: ``engine.workers`` when set, else as many as the cluster's CPUs (GPUs with
        ``cuda``) hold now. The driver keeps the rest queued, so it decides which run starts next."""
        if self.engine.workers > 0:
            return self.engine.workers
        resources = ray.cluster_resources()
        if self.engine.gpus_per_run:
            return max(int(resources.get("GPU", 0) // self.engine.gpus_per_run), 1)
        return max(int(resources.get("CPU", 1) // max(self.engine.threads, 1)), 1)

    def run(self, queue: list[RunSpec], runs_dir: Path, results: dict, failures: list[Failure],
            bar: SweepBar) -> None:
        """Start the queued runs as Ray tasks, at most :meth:`slots` in flight, each as soon as a slot is free
        and its teacher (if any) has finished (:func:`~powerbeam.experiments.sweep.next_ready`), and collect
        them."""
        queue = list(queue)
        flight: dict[ray.ObjectRef, RunSpec] = {}
        absolute = str(Path(runs_dir).resolve())
        while queue or flight:
            cap = self.slots()
            while len(flight) < cap:
                spec = next_ready(queue, results, failures, {s.name for s in flight.values()})
                if spec is None:
                    break
                ref = run_task.options(
                    name=f"{spec.experiment}/{spec.name}", num_cpus=self.engine.threads,
                    num_gpus=self.engine.gpus_per_run,
                    max_retries=MAX_RETRIES, retry_exceptions=False,
                ).remote(spec, absolute, self.engine.device, self.engine.threads, self.progress)
                flight[ref] = spec
            if not flight:
                break
            ready, _ = ray.wait(list(flight), num_returns=1, timeout=POLL_S)
            for ref in ready:
                spec = flight.pop(ref)
                try:
                    result, node = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    failures.append(Failure(spec.name, last_line(exc.cause or exc)))
                except ray.exceptions.RayError as exc:
                    failures.append(Failure(spec.name, f"{type(exc).__name__} after {MAX_RETRIES} retries"))
                else:
                    results[spec.name] = result
                    self.nodes_used[node] = self.nodes_used.get(node, 0) + 1
                self.progress.forget.remote(spec.name)
                bar.run_finished(spec.name)
            snapshot = ray.get(self.progress.snapshot.remote())
            names = {s.name for s in flight.values()}
            bar.update({n: v for n, v in snapshot.items() if n in names})

    def describe(self) -> dict:
        """The summary's record of where the runs executed: engine, address, nodes and resources."""
        nodes = [{"node_id": n["NodeID"], "address": n.get("NodeManagerAddress"), "alive": bool(n.get("Alive")),
                  "resources": {k: v for k, v in n.get("Resources", {}).items() if k in ("CPU", "GPU")},
                  "runs": self.nodes_used.get(n["NodeID"], 0)} for n in ray.nodes()]
        isolation = ("cluster" if self.engine.address else
                     "loopback-only network namespace" if self.isolated else "token authentication")
        return {"engine": EngineKind.RAY, "address": self.engine.address or "embedded (127.0.0.1)",
                "embedded": self.engine.address is None, "isolation": isolation, "nodes": nodes,
                "nodes_used": sum(1 for n in nodes if n["runs"]),
                "resources": {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")},
                "per_run": {"num_cpus": self.engine.threads, "num_gpus": self.engine.gpus_per_run},
                "ray_version": ray.__version__}


def run_ray(queue: list[RunSpec], runs_dir: Path, engine: Engine, results: dict, failures: list[Failure],
            bar: SweepBar, isolated: bool = False) -> dict:
    """Run the queued runs on Ray (a run whose teacher failed fails too); returns the engine record."""
    with RaySweep(engine, isolated) as sweep:
        sweep.run(queue, runs_dir, results, failures, bar)
        return sweep.describe()


# --- the embedded instance in its own network namespace -------------------------------------------------

def _unshare_command() -> list[str] | None:
    """``unshare --net`` (plus ``--map-root-user`` when not root) if it works here, else None."""
    exe = shutil.which("unshare")
    if exe is None:
        return None
    command = [exe, "--net"] + ([] if os.geteuid() == 0 else ["--map-root-user"])
    try:
        probe = subprocess.run([*command, "true"], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return command if probe.returncode == 0 else None


def bring_up_loopback() -> None:
    """Set ``lo`` up (a new network namespace starts with it down), as ``ip link set lo up`` does."""
    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = struct.pack("16sH14s", b"lo", 0, b"")
        flags = struct.unpack("16sH14s", fcntl.ioctl(s, siocgifflags, request))[1]
        fcntl.ioctl(s, siocsifflags, struct.pack("16sH14s", b"lo", flags | iff_up, b""))


def run_embedded(queue: list[RunSpec], runs_dir: Path, engine: Engine, results: dict,
                 failures: list[Failure], bar: SweepBar, say=None) -> dict:
    """The embedded instance for these runs: in a child process in its own loopback-only network namespace
    when permitted (it draws the sweep's bar on the same stderr), else here with token authentication."""
    command = _unshare_command()
    if command is None:
        if say is not None:
            say("powerbeam: cannot create a network namespace here (unshare --net not permitted): the local Ray "
                "instance listens on this machine's interfaces, with Ray's token authentication on")
        return run_ray(queue, runs_dir, engine, results, failures, bar)
    with tempfile.TemporaryDirectory(prefix="powerbeam-ray-") as folder:
        job, answer = Path(folder) / "job.pkl", Path(folder) / "answer.pkl"
        job.write_bytes(pickle.dumps({"queue": queue, "runs_dir": str(Path(runs_dir).resolve()), "engine": engine,
                                      "results": results, "total": bar.bar.total, "enabled": not bar.bar.disable}))
        bar.bar.clear()
        bar.bar.disable = True  # the child draws the sweep's bar from here on
        child = subprocess.Popen([*command, sys.executable, "-m", "powerbeam.experiments.ray_engine", str(job),
                                  str(answer)])
        try:
            code = child.wait()
        except KeyboardInterrupt:
            # Ctrl-C reached the child too (one process group): let it stop its Ray instance, then stop.
            try:
                child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()
            raise
        reply = pickle.loads(answer.read_bytes()) if answer.is_file() else {}
        if "error" in reply:
            raise ExperimentError(reply["error"])
        if code != 0 or "results" not in reply:
            raise ExperimentError(f"the sweep's local Ray instance exited with code {code}; the finished "
                                  "runs are kept, the same command reruns the others")
    results.update(reply["results"])
    failures.extend(reply["failures"])
    bar.finished = len(results) + len(failures)
    return reply["engine"]


def _isolated_main(job_path: str, answer_path: str) -> int:
    """The child of :func:`run_embedded`, inside the new namespace: ``lo`` up, Ray, the runs, the answer."""
    bring_up_loopback()
    job = pickle.loads(Path(job_path).read_bytes())
    results, failures = dict(job["results"]), []
    bar = SweepBar(job["total"], job["enabled"], done=len(results))
    try:
        info = run_ray(job["queue"], Path(job["runs_dir"]), job["engine"], results, failures, bar, isolated=True)
    except UserError as exc:  # one line, said by the parent
        Path(answer_path).write_bytes(pickle.dumps({"error": str(exc)}))
        return 1
    finally:
        bar.close()
    Path(answer_path).write_bytes(pickle.dumps({"results": results, "failures": failures, "engine": info}))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(_isolated_main(*sys.argv[1:3]))
    except KeyboardInterrupt:  # Ctrl-C: the parent says "interrupted"; Ray's processes end with this driver
        sys.exit(130)
