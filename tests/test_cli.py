"""The powerbeam console command: help, run summary, user errors, failures, clean shutdown."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from powerbeam.config import parse_run_config
from powerbeam.launcher import LaunchError, launch
from tests.helpers import ENTRY as POWERBEAM
from tests.helpers import assert_one_line, descendants, recorded_phase_means

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)



def powerbeam(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(POWERBEAM + list(args), capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("sub", [[], ["run"], ["plant"], ["controller"]])
def test_help(sub: list[str]) -> None:
    out = powerbeam(*sub, "--help")
    assert out.returncode == 0 and "Usage:" in out.stdout


def test_run_json_summary(tmp_path) -> None:
    recording = tmp_path / "run.mcap"
    out = powerbeam("run", "--exchanges", "400", "--seed", "2", "--json", "--out", str(recording))
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    for key in ("exchanges", "mean_metric", "final_metric", "exchanges_per_s", "rtt_p50_us", "rtt_p99_us",
                "overruns", "phases"):
        assert key in s, key
    assert s["exchanges"] == 400
    (phase,) = s["phases"]
    assert phase["name"] == "run" and phase["exchanges"] == 400
    # The summary's mean is the mean of the recorded APPLY frames (SPGD's probe frames excluded), read back here.
    recorded = recorded_phase_means(recording)
    assert set(recorded) == {"run"}
    assert s["mean_metric"] == pytest.approx(recorded["run"], rel=1e-6)
    assert phase["mean_metric"] == pytest.approx(recorded["run"], rel=1e-6)
    assert s["rtt_p50_us"] > 0 and s["exchanges_per_s"] > 0


def test_run_human_summary_and_none_controller(tmp_path) -> None:
    out = powerbeam("run", "--exchanges", "100", "--controller", "none", "--out", str(tmp_path / "run.mcap"))
    assert out.returncode == 0, out.stderr
    assert "controller none" in out.stdout and "mean 0.422" in out.stdout


def test_user_errors_are_one_line_from_the_console_script() -> None:
    """The installed console script (a process of its own), on a configuration error (the other configuration
    errors go through the same entry point in process: tests/test_errors.py)."""
    script = Path(sys.executable).parent / "powerbeam"  # where pip put it for this interpreter, on PATH or not
    out = subprocess.run([str(script if script.is_file() else shutil.which("powerbeam")), "run", "--set",
                          "plant.beta1=-1"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert_one_line(out.stderr, "beta1")


@pytest.mark.parametrize(
    "args, text",
    [
        (["plant", "--listen", "bogus/endpoint"], "endpoint"),
        (["controller", "--connect", "tcp/127.0.0.1:1", "--wait-timeout", "0.5"], "not found within"),
    ],
)
def test_service_errors_are_one_line(args: list[str], text: str) -> None:
    """Refused by a service that has started (its session, its endpoints): as a process, as a user runs it."""
    out = powerbeam(*args, timeout=60)
    assert out.returncode != 0
    assert_one_line(out.stderr, text)


def test_failed_child_is_named_and_others_stopped(tmp_path) -> None:
    def kill_plant_soon(children):
        plant = children[0]

        def later():
            time.sleep(2.0)
            plant.process.kill()

        import threading

        threading.Thread(target=later, daemon=True).start()

    with pytest.raises(LaunchError, match="plant exited early") as err:
        launch(parse_run_config({"timeout_s": 60, "controller": {"exchanges": 10_000_000},
                                 "recorder": {"out": str(tmp_path / "run.mcap")}}), on_start=kill_plant_soon)
    assert not descendants()
    logs = Path(str(err.value).rsplit("(logs in ", 1)[1].rstrip(")"))  # a failed run keeps its logs, and says where
    assert (logs / "plant.log").exists() and (logs / "controller.log").exists()


def test_a_run_that_succeeds_leaves_no_temporary_folder(tmp_path, monkeypatch) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    summary = launch(parse_run_config({"controller": {"exchanges": 20}, "recorder": {"enabled": False}}))
    assert summary["exchanges"] == 20 and "logs" not in summary
    assert not list(tmp_path.glob("powerbeam-run-*"))


def _default_sigint() -> None:
    # A suite started as a background job of a non-interactive shell inherits SIGINT ignored, and an
    # ignored signal stays ignored across exec: give the run the terminal's default, as a user's has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_stops_everything(tmp_path) -> None:
    proc = subprocess.Popen(POWERBEAM + ["run", "--exchanges", "100000000", "--out", str(tmp_path / "run.mcap")],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    parent = psutil.Process(proc.pid)
    kids: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 30
        while len(parent.children()) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        kids = parent.children(recursive=True)
        assert len(kids) >= 2
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err
        assert "Traceback" not in err
        gone, alive = psutil.wait_procs(kids, timeout=10)
        assert not alive
    finally:  # never leave a 10^8-iteration run behind to load the rest of the suite
        for p in [*kids, parent]:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass


def _readme_verbs() -> list[list[str]]:
    """Every command of the README's command table: ``bench latency|plant`` is two, ``control status|train on``
    two; words stop at the first option or placeholder (FILE, NAME, ...)."""
    import re

    rows = [line for line in (Path(__file__).parent.parent / "README.md").read_text().splitlines()
            if line.startswith("| `powerbeam ")]
    verbs = []
    for row in rows:
        pieces = row.split("`")[1].removeprefix("powerbeam ").replace("\\|", "|").split("|")
        first = pieces[0].split()
        prefix, alternatives = first[:-1], [first[-1]] + pieces[1:]
        for alternative in alternatives:
            words = prefix + alternative.split()
            end = next((i for i, w in enumerate(words) if w.startswith("-") or re.fullmatch(r"[A-Z_.]+", w)),
                       len(words))
            verbs.append(words[:end])
    return verbs


def test_every_command_in_the_readme_exists_and_has_help() -> None:
    from click.testing import CliRunner

    from powerbeam.cli import cli

    verbs = _readme_verbs()
    assert len(verbs) >= 25 and ["bench", "lab"] in verbs and ["fake", "camera"] in verbs
    for verb in verbs:
        out = CliRunner().invoke(cli, [*verb, "--help"])
        assert out.exit_code == 0 and "Usage: " in out.output, (verb, out.output)
