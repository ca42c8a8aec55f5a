"""Where an experiment's runs execute (powerbeam.experiments.sweep, ray_engine, estimate).

The engine choice, the wall-time estimate for N nodes against a hand-scheduled case, a run that
fails for its own reasons (reported by name, the others finish, the same command resumes), and a
tiny figure 11 sweep on a two-node Ray cluster inside the test's own loopback-only network
namespace with one node killed mid-sweep (tests/ray_two_nodes.py).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import pytest

from powerbeam.experiments.definitions import runs
from powerbeam.experiments.estimate import scheduled_wall
from powerbeam.experiments.spec import ExperimentError
from powerbeam.experiments.sweep import RAY_ADDRESS_ENV, Engine, choose_engine, queue_order, run_all
from powerbeam.launcher import free_port

HERE = Path(__file__).parent

# Ray instances (embedded or `ray start`) run one at a time: pytest-xdist keeps these modules on one worker.
pytestmark = pytest.mark.xdist_group("ray")


def test_engine_choice(monkeypatch) -> None:
    monkeypatch.delenv(RAY_ADDRESS_ENV, raising=False)
    assert choose_engine(None, 1) == Engine("local", 1)
    assert choose_engine(1, 2) == Engine("local", 1)
    assert choose_engine(None, 2) == Engine("ray", 2)
    assert choose_engine(3, 1, device="cuda").kind == "ray"
    assert choose_engine(None, 1, address="10.0.0.5:6379") == Engine("ray", 0, "10.0.0.5:6379")
    monkeypatch.setenv(RAY_ADDRESS_ENV, "head:6379")
    assert choose_engine(None, 1) == Engine("ray", 0, "head:6379")  # Ray's own convention
    assert choose_engine(4, 1).workers == 4  # on a cluster: the most runs in flight
    with pytest.raises(ExperimentError, match="workers must be >= 1"):
        choose_engine(0, 1)


class _Run(NamedTuple):
    """What the schedule reads of a run spec: its name and the run it depends on (a teacher, or a network's run)."""

    name: str
    depends_on: str | None = None


def test_scheduled_wall_is_the_drivers_schedule() -> None:
    def wall(runs: list[tuple[str, float, str | None]], slots: int) -> float:
        return scheduled_wall([_Run(n, t) for n, _, t in runs], {n: d for n, d, _ in runs}, slots)

    # By hand, in queue order to the first free slot: three slots 7 | 5+2 | 4+3 -> 7; two slots 7+3 | 5+4+2
    # -> 11; one slot: the sum.
    independent = [(f"r{i}", d, None) for i, d in enumerate([7.0, 5.0, 4.0, 3.0, 2.0])]
    assert wall(independent, 3) == 7.0
    assert wall(independent, 2) == 11.0
    assert wall(independent, 1) == 21.0
    assert wall(independent, 10) == 7.0
    # A clone run starts when its own teacher has finished and a slot is free, not after every teacher-less
    # run: two slots, A (10) | B (1) then B's clone (3) -> 10 (waiting for every teacher-less run: 13).
    assert wall([("A", 10.0, None), ("B", 1.0, None), ("clone-B", 3.0, "B")], 2) == 10.0
    # ... and waits for it when it is the last to finish: A's clone after A -> 10 + 3.
    assert wall([("A", 10.0, None), ("B", 1.0, None), ("clone-A", 3.0, "A")], 2) == 13.0


def test_next_ready_starts_a_bound_as_soon_as_its_teacher_has_finished() -> None:
    """The driver's choice (local and Ray alike): the first queued run that can start; a run whose teacher
    failed, or waits on nothing that can still finish, fails with that reason instead of holding the queue."""
    from powerbeam.experiments.sweep import next_ready

    specs = runs("fig8", "tiny", 1)
    plain, fitted = (next(s for s in specs if (s.teacher is None) == alone) for alone in (True, False))

    def spec(name: str, teacher: str | None = None):
        return replace(fitted if teacher else plain, name=name, teacher=teacher)

    a, b, bound_a, bound_b = spec("a"), spec("b"), spec("bound-a", "a"), spec("bound-b", "b")
    queue = queue_order([bound_a, a, bound_b, b])
    assert [s.name for s in queue] == ["a", "bound-a", "b", "bound-b"]  # each right after its teacher
    failures: list = []
    assert next_ready(queue, {}, failures, set()) is a
    assert next_ready(queue, {}, failures, {"a"}) is b  # bound-a waits for a
    assert next_ready(queue, {}, failures, {"a", "b"}) is None  # both bounds wait: their teachers run
    assert next_ready(queue, {"b": object()}, failures, {"a"}) is bound_b  # a still runs: b's bound starts
    assert [s.name for s in queue] == ["bound-a"] and not failures
    # One worker, independent runs still queued: the bound starts as soon as its teacher has finished.
    c, d = spec("c"), spec("d")
    one_worker = queue_order([a, c, bound_a, d])
    first = next_ready(one_worker, {}, [], set())
    assert first is a and next_ready(one_worker, {"a": object()}, [], set()) is bound_a
    assert next_ready(queue, {"b": object()}, failures, set()) is None  # a failed (not finished, not running)
    assert not queue and [f.name for f in failures] == ["bound-a"] and "its teacher run a " in failures[0].message
    # A transfer test run waits for the run whose trained network it loads.
    transfer = runs("transfer", "tiny", 1)
    queue = queue_order(list(transfer))
    position = {s.name: i for i, s in enumerate(queue)}
    assert sorted(position) == sorted(s.name for s in transfer)
    assert all(position[s.network_from] < position[s.name] for s in transfer if s.network_from is not None)
    test = next(s for s in transfer if s.network_from == "gradient-train-s1")
    failures = []
    assert next_ready([test], {}, failures, {"gradient-train-s1"}) is None and not failures
    assert next_ready([test], {"gradient-train-s1": object()}, failures, set()) is test
    assert next_ready([test], {}, failures, set()) is None
    assert "the run whose network it loads, gradient-train-s1, did not finish" in failures[0].message
    # Runs that wait on each other, nothing running: they fail rather than wait forever.
    loop = [spec("x", "y"), spec("y", "x")]
    failures = []
    assert next_ready(loop, {}, failures, set()) is None and not loop and len(failures) == 2


@pytest.mark.long
def test_a_failing_run_is_named_and_the_others_finish(tmp_path: Path) -> None:
    good, other = runs("fig6", "tiny", 1)[:2]
    bad = replace(good, name=good.name + "-broken", settings={**good.settings, "no_such_setting": 1})
    swept = run_all([good, bad, other], tmp_path, progress=False)
    assert sorted(swept.results) == sorted([good.name, other.name])
    assert [f.name for f in swept.failures] == [bad.name]
    assert "no_such_setting" in swept.failures[0].message and "\n" not in swept.failures[0].message
    with pytest.raises(ExperimentError, match=rf"1 run\(s\) failed \({bad.name}: .*no_such_setting"):
        swept.raise_failures()
    assert swept.engine["engine"] == "local"
    again = run_all([good, other], tmp_path, progress=False)  # the same command resumes: nothing rerun
    assert all(r.skipped for r in again.results.values())


@pytest.mark.long
def test_estimate_for_nodes(tmp_path: Path) -> None:
    """``--estimate --nodes N``: the one-after-another total and the scheduled wall time, from the same per-run
    costs."""
    from click.testing import CliRunner

    from powerbeam.cli.experiment import experiment_command

    result = CliRunner().invoke(experiment_command, ["fig6", "--preset", "tiny", "--estimate", "--nodes", "3",
                                                     "--workers", "2", "--out", str(tmp_path), "--json",
                                                     "--no-progress"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    estimate = json.loads(result.output)
    per_run = estimate["per_run_s"]
    assert estimate["nodes"] == 3 and estimate["runs_per_node"] == 2
    assert estimate["total_s"] == pytest.approx(sum(per_run.values()))
    specs = runs("fig6", "tiny", 1)
    assert estimate["wall_s"] == pytest.approx(scheduled_wall(queue_order(specs), per_run, 6))
    assert max(per_run.values()) <= estimate["wall_s"] < estimate["total_s"]
    bad = CliRunner().invoke(experiment_command, ["fig11", "--preset", "tiny", "--estimate", "--nodes", "0",
                                                  "--out", str(tmp_path)])
    assert bad.exit_code == 1 and "--nodes and --workers must be >= 1" in bad.output
    alone = CliRunner().invoke(experiment_command, ["fig6", "--preset", "tiny", "--nodes", "2", "--out", str(tmp_path)])
    assert alone.exit_code == 1 and alone.output.strip().splitlines() == [
        "Error: --nodes goes with --estimate (a sweep runs on the nodes of its Ray cluster: --ray-address)"]


def _namespaces() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "--net", "true"], capture_output=True).returncode == 0


@pytest.mark.hil
@pytest.mark.skipif(not _namespaces(), reason="needs network namespaces (unshare --net)")
def test_a_two_node_ray_cluster_finishes_the_sweep_when_a_node_dies(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    done = subprocess.run(["unshare", "--net", sys.executable, str(HERE / "ray_two_nodes.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["exit_code"] == 0, report["log"]
    assert report["killed_after_runs"] is not None, "the sweep ended before the worker node could be killed"
    cluster = report["cluster"]
    assert cluster["engine"] == "ray" and cluster["address"] == "127.0.0.1:6390"
    assert len(cluster["nodes"]) == 2 and {n["address"] for n in cluster["nodes"]} == {"127.0.0.1"}
    assert sorted(n["alive"] for n in cluster["nodes"]) == [False, True]  # the killed one is known dead
    assert sum(n["runs"] for n in cluster["nodes"]) == len(runs("fig8", "tiny", 1))
    assert all(not r["skipped"] and r["exchanges"] > 0 for r in report["runs"].values())
    assert set(report["runs"]) == {s.name for s in runs("fig8", "tiny", 1)}
    failing = report["failing"]
    assert failing["finished"] == [failing["good"]]
    assert [name for name, _ in failing["failures"]] == [failing["bad"]]
    assert "no_such_setting" in failing["failures"][0][1]


def test_a_cluster_address_that_refuses_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    from click.testing import CliRunner

    from powerbeam.cli.experiment import experiment_command

    port = free_port()  # a port nothing listens on
    result = CliRunner().invoke(experiment_command, ["fig6", "--preset", "tiny", "--ray-address", f"127.0.0.1:{port}",
                                                     "--out", str(tmp_path), "--no-progress"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: no Ray cluster at 127.0.0.1:{port}: Connection refused (start one with `ray start --head`, or check "
        "--ray-address / RAY_ADDRESS)"]
    runs_dir = tmp_path / "tiny" / "fig6" / "runs"
    assert not runs_dir.exists() or not any(runs_dir.iterdir())  # nothing half started
