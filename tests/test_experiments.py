"""The paper's experiments (powerbeam.experiments, `powerbeam experiment`) on the tiny preset.

Each experiment runs end to end in a temporary directory: MCAP recordings readable with
recorder.reading.RecordingScan (frames, commands, rig description, phase switches, run
metadata), PNG figures, summary.json with its numbers; a second invocation resumes
(finished runs skipped, an unfinished one redone); bad input gives one line and exit 1.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from powerbeam.cli.experiment import experiment_command
from powerbeam.config import parse_run_config
from powerbeam.experiments import EXPERIMENTS, ExperimentError, RunSpec, runs
from powerbeam.experiments.experiment import experiment_directory
from powerbeam.experiments.spec import Role
from powerbeam.experiments.trace import Trace
from protocol.codec import decode_command, decode_frame, decode_rig_description
from recorder.reading import RecordingScan
from tests.helpers import recorded_phase_means

# Ray instances (embedded or `ray start`) run one at a time: pytest-xdist keeps these modules on one worker.
pytestmark = pytest.mark.xdist_group("ray")


def invoke(*args: str):
    return CliRunner().invoke(experiment_command, list(args), catch_exceptions=False)


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("experiments")


def _ensure(out: Path, name: str) -> Path:
    """The tiny experiment's directory, run first if this test runs alone."""
    directory = out / "tiny" / name
    if not (directory / "summary.json").exists():
        assert invoke(name, "--preset", "tiny", "--out", str(out), "--no-progress").exit_code == 0
    return directory


def _check_recording(run_dir: Path, run: dict, spec) -> None:
    scan = RecordingScan(run_dir / "recording.mcap")
    counts: dict[str, int] = {}
    description = None
    phases = []
    for msg in scan.messages():
        leaf = msg.topic.rsplit("/", 1)[-1]
        counts[leaf] = counts.get(leaf, 0) + 1
        if leaf == "info":
            description = decode_rig_description(msg.data)
        elif leaf == "frame":
            decode_frame(msg.data, channels=description.num_channels)
        elif leaf == "command":
            decode_command(msg.data, channels=description.num_channels)
        elif leaf == "phase":
            phases.append(json.loads(msg.data)["phase"])
    assert scan.complete and scan.stop_reason is None
    assert description is not None and counts["info"] == 1
    # Tiny records every frame; every exchange has its command, plus the answer to the last frame.
    assert counts["frame"] == run["exchanges"]
    assert counts["command"] == run["exchanges"] + 1
    assert phases == [p["name"] for p in run["phases"]]
    assert {"software", "run_config", "experiment", "rig_description", "recorder_summary"} <= set(scan.metadata)
    assert json.loads(scan.metadata["recorder_summary"]["dropped"]) == 0
    # One run_config shape in every recording: the RunConfig that re-runs it (as `powerbeam run` records it).
    config = parse_run_config(scan.run_config())
    assert config.seed == spec.seed and config.controller.name.value == spec.controller
    assert json.loads(scan.metadata["experiment"]["spec"]) == spec.to_json()


@pytest.mark.long
@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_tiny_experiment_writes_recordings_figures_and_summary(out: Path, name: str) -> None:
    result = invoke(name, "--preset", "tiny", "--out", str(out), "--no-progress")
    assert result.exit_code == 0, result.output
    directory = out / "tiny" / name
    summary = json.loads((directory / "summary.json").read_text())
    specs = runs(name, "tiny", 1)
    assert set(summary["runs"]) == {s.name for s in specs}
    assert summary["numbers"] and summary["paper"] == EXPERIMENTS[name].paper
    if EXPERIMENTS[name].default_workers > 1:  # figure 11: 2 workers on the embedded Ray instance
        cluster = summary["cluster"]
        assert summary["engine"] == "ray" and cluster["embedded"]
        assert [n["address"] for n in cluster["nodes"]] == ["127.0.0.1"] and cluster["resources"]["CPU"] == 2
    else:
        assert summary["engine"] == "local" and summary["cluster"]["nodes"] is None
    for figure in summary["figures"]:
        assert (directory / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for spec in specs:
        run = summary["runs"][spec.name]
        assert run["exchanges"] == spec.exchanges and not run["skipped"]
        _check_recording(directory / run["directory"], run, spec)
        trace = Trace.load(directory / run["directory"] / "trace.npz")
        assert trace.metric.size == spec.steps and np.all((trace.metric >= 0) & (trace.metric <= 1.0 + 1e-6))
        if spec.train_steps is not None and spec.controller != "none":
            first = "train" if spec.controller.startswith("ai") else "iterate"
            assert int(np.sum(trace.phase_mask(first))) == spec.train_steps


@pytest.mark.long
def test_numbers_are_the_runs_means(out: Path) -> None:
    """fig10: SPGD switched off holds its last control; the numbers are the phase means of the recorded APPLY
    frames (read from the MCAP, not from the traces the numbers were computed from)."""
    directory = _ensure(out, "fig10")
    summary = json.loads((directory / "summary.json").read_text())
    spgd = Trace.load(directory / summary["runs"]["spgd-s1"]["directory"] / "trace.npz")
    held = spgd.phase_mask("hold")
    assert held.any() and np.all(spgd.control[held] == spgd.control[held][0])
    numbers = summary["numbers"]
    spgd_means = recorded_phase_means(directory / summary["runs"]["spgd-s1"]["directory"] / "recording.mcap")
    assert set(spgd_means) == {"iterate", "hold"}
    assert numbers["spgd_on"] == pytest.approx(spgd_means["iterate"], rel=1e-6)
    assert numbers["spgd_off"] == pytest.approx(spgd_means["hold"], rel=1e-6)
    ai_means = recorded_phase_means(directory / summary["runs"]["ai-soft-s1"]["directory"] / "recording.mcap")
    assert numbers["ai_soft_train"] == pytest.approx(ai_means["train"], rel=1e-6)
    assert numbers["ai_soft_inference"] == pytest.approx(ai_means["inference"], rel=1e-6)


@pytest.mark.long
def test_resume_skips_finished_runs_and_redoes_unfinished(out: Path) -> None:
    directory = _ensure(out, "fig8")
    first = json.loads((directory / "summary.json").read_text())
    keep, redo = "none-s1", "ai-soft-zernike-s1"
    kept_recording = directory / first["runs"][keep]["directory"] / "recording.mcap"
    stamp = kept_recording.stat().st_mtime_ns
    # An interrupted run: its summary was never written.
    (directory / first["runs"][redo]["directory"] / "summary.json").unlink()
    result = invoke("fig8", "--preset", "tiny", "--out", str(out), "--no-progress", "--json")
    assert result.exit_code == 0, result.output
    second = json.loads((directory / "summary.json").read_text())
    assert second["runs"][keep]["skipped"] and not second["runs"][redo]["skipped"]
    assert second["resumed_runs"] == len(first["runs"]) - 1
    assert kept_recording.stat().st_mtime_ns == stamp
    assert second["numbers"] == first["numbers"]  # fixed seeds: the redone run is the same run


@pytest.mark.long
def test_a_finished_sweep_resumes_without_starting_ray(out: Path) -> None:
    """fig11 (2 workers: Ray) again with every run finished: nothing is started, the numbers are the same."""
    directory = _ensure(out, "fig11")
    first = json.loads((directory / "summary.json").read_text())
    result = invoke("fig11", "--preset", "tiny", "--out", str(out), "--no-progress", "--json")
    assert result.exit_code == 0, result.output
    second = json.loads((directory / "summary.json").read_text())
    assert second["resumed_runs"] == len(second["runs"]) and second["cluster"]["resumed"]
    assert second["cluster"]["nodes"] is None and second["numbers"] == first["numbers"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["fig7"], "unknown experiment 'fig7'"),
        (["fig8", "--preset", "huge"], "unknown preset 'huge'"),
        (["fig8", "--seed", "-1", "--preset", "tiny"], "seed must be >= 0"),
        (["fig8", "--seeds", "0", "--preset", "tiny"], "seeds must be >= 1"),
        (["fig8", "--train-factor", "0.5", "--preset", "tiny"], "train factor must be >= 1"),
    ],
)
def test_bad_input_is_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    result = invoke(*args, "--out", str(tmp_path))
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in result.output


def test_cuda_without_a_gpu_is_one_line(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    result = invoke("fig8", "--preset", "tiny", "--device", "cuda", "--out", str(tmp_path))
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1


def test_spec_counts_exchanges() -> None:
    spgd = RunSpec(experiment="x", name="s", label="s", scenario="beam", controller="spgd", role=Role.SPGD, seed=0,
                   steps=10, train_steps=6)
    assert (spgd.exchanges, spgd.train_exchanges) == (16, 12)
    none = RunSpec(experiment="x", name="n", label="n", scenario="beam", controller="none", role=Role.OPEN, seed=0,
                   steps=10)
    assert none.exchanges == 10
    with pytest.raises(ExperimentError):
        RunSpec(experiment="x", name="b", label="b", scenario="beam", controller="ai", role=Role.LEARNER, seed=0,
                steps=5, train_steps=6)


def test_run_lists_per_conditioning_seeds_and_train_factor() -> None:
    image = runs("fig9", "tiny", 1, seeds=2)
    names = [s.name for s in image]
    assert len(names) == len(set(names)) == 14 and {s.seed for s in image} == {1, 2}
    # Beside the paper's AI: the probe-regression learner; the references include the centroid law everywhere.
    assert next(s for s in image if s.name == "gradient-s1").controller == "ai-gradient"
    sweep = runs("fig11", "tiny", 1)
    for group in {s.group for s in sweep}:
        assert {s.controller for s in sweep if s.group == group} >= {"none", "spgd", "centroid", "ai", "ai-gradient"}
    clone = next(s for s in image if s.name == "clone-s2")
    assert clone.teacher == "spgd-s2" and clone.train_steps == 0 and clone.seed == 2
    assert next(s for s in image if s.name == "spgd-s1").settings["offset"] == "focus"
    literal = runs("fig9", "tiny", 1, conditioning="paper-literal")
    assert [s.name for s in literal] == ["none-s1", "ai-soft-zernike-s1"]
    assert literal[1].settings["conditioning"] == "paper-literal"
    assert all(s.teacher is None for s in literal)
    # Twice the training, the same inference window, every run as long as the AI's.
    base, longer = runs("fig9", "tiny", 1), runs("fig9", "tiny", 1, train_factor=2.0)
    for a, b in zip(base, longer, strict=True):
        assert b.steps - (b.train_steps or 0) == a.steps - (a.train_steps or 0) or b.train_steps in (None, 0)
        assert b.steps == a.steps + 40
    assert runs("fig6", "tiny", 1, seeds=3) == runs("fig6", "tiny", 1)  # figure 6 has its own seed list


def test_zernike_probes_change_only_the_channel_networks(tmp_path: Path) -> None:
    """``--probes zernike``: figure 10's AI runs and its SPGD clone (the same network) probe in Zernike modes; the
    references, the Zernike-space figures and the combined mode (its SPGD draws the probes) do not change."""
    for name in ("fig8", "fig10", "fig11"):
        base, modal = runs(name, "tiny", 1), runs(name, "tiny", 1, probes="zernike")
        assert [s.name for s in base] == [s.name for s in modal]
        for a, b in zip(base, modal, strict=True):
            changed = a.controller == "ai" and a.settings.get("space") == "channels"
            assert b.settings == ({**a.settings, "probe_basis": "zernike", "a_sigma": 0.08, "b_sigma": 0.01}
                                  if changed else a.settings), a.name
    assert {s.name for s in runs("fig10", "tiny", 1, probes="zernike") if "probe_basis" in s.settings} == {
        "ai-soft-s1", "ai-aggressive-s1", "clone-s1"}
    with pytest.raises(ExperimentError, match="unknown probes 'modes'"):
        runs("fig10", "tiny", 1, probes="modes")
    folder = experiment_directory(tmp_path, "fig10", "fast", probes="zernike")
    assert folder == tmp_path / "fast-zernike-probes" / "fig10"
    result = invoke("fig10", "--preset", "tiny", "--probes", "modes", "--out", str(tmp_path), "--no-progress")
    assert result.exit_code == 2 and "'modes' is not one of 'channels', 'zernike'" in result.output


def test_ai_settings_change_only_the_ai_runs(tmp_path: Path) -> None:
    """``--ai KEY=VALUE``: every AI run (the pure AI, the combined mode, the clone) takes the setting, the
    references do not; a setting that is no AIConfig field, out of its range or the experiment's own is one line."""
    base, tuned = runs("fig11", "tiny", 1), runs("fig11", "tiny", 1, ai_settings={"learning_rate": 4e-4})
    assert [s.name for s in base] == [s.name for s in tuned]
    changed = {b.name for a, b in zip(base, tuned, strict=True) if a.settings != b.settings}
    assert changed == {s.name for s in base if s.controller in ("ai", "ai-spgd", "ai-gradient")}
    assert any(n.startswith("ai-spgd-") for n in changed) and any(n.startswith("clone-") for n in changed)
    assert all(s.settings["learning_rate"] == 4e-4 for s in tuned if s.name in changed)
    folder = experiment_directory(tmp_path, "fig11", "fast", ai_settings={"learning_rate": 4e-4, "a_learning_rate": 0})
    assert folder == tmp_path / "fast-ai-a_learning_rate=0-learning_rate=0.0004" / "fig11"
    for item, message in (("lerning_rate=1e-4", "unknown AI setting 'lerning_rate'"),
                          ("learning_rate=-1", "AI setting learning_rate=-1: Input should be greater than or equal"),
                          ("seed=3", "AI setting 'seed' is set by the experiment itself"),
                          ("learning_rate", "is not of the form key=value")):
        result = invoke("fig11", "--preset", "tiny", "--ai", item, "--out", str(tmp_path), "--no-progress")
        assert result.exit_code == 1 and message in result.output, result.output
        assert "Traceback" not in result.output
    assert not any(tmp_path.iterdir())  # nothing started


def test_control_speed_measures_how_far_the_control_moves_in_training(tmp_path) -> None:
    """scripts/control_speed.py (figure 11's training diagnostic): a control ramping at 0.01 per exchange in
    training moves 0.01 lag per lag, whatever it does after; the AI's over SPGD's is the ratio of slopes."""
    import importlib.util
    import subprocess
    import sys

    from plant.scenarios import make_rig

    script = Path(__file__).resolve().parents[1] / "scripts" / "control_speed.py"
    spec = importlib.util.spec_from_file_location("control_speed", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    desc = make_rig("tracking").describe()

    def trace(slope: float) -> Trace:
        n = 600
        control = np.outer(np.arange(n) * slope, np.ones(2))
        control[400:] = 0.0  # the second phase does not count
        phase = (np.arange(n) >= 400).astype(np.uint8)
        return Trace(time_s=np.arange(n) * 1e-3, metric=np.full(n, 0.5), control=control, phase=phase,
                     phase_names=["iterate", "hold"], image=np.zeros((4, 4), np.float32), description=desc)

    speed = module.control_speed(trace(0.01), skip=100)
    assert speed["lag_2"] == pytest.approx(0.02) and speed["lag_200"] == pytest.approx(2.0)
    assert speed["mean_metric"] == pytest.approx(0.5)
    for name, slope in (("ai-p1", 0.005), ("spgd-p1", 0.02)):
        (tmp_path / name).mkdir()
        trace(slope).save(tmp_path / name / "trace.npz")
    out = subprocess.run([sys.executable, str(script), str(tmp_path), "--skip", "100", "--json"],
                         capture_output=True, text=True, check=True)
    ratios = json.loads(out.stdout)["ai_over_spgd"]["p1"]
    assert ratios == pytest.approx({"lag_2": 0.25, "lag_20": 0.25, "lag_200": 0.25})


def test_the_trace_keeps_the_spot_centroid_and_the_numbers_its_jitter() -> None:
    """A spot drawn at known offsets from the image centre: the trace's centroid is each offset (pixels), and
    the inference detail's jitter is their RMS distance from their mean; J by quarters and the lowest J too."""
    from types import SimpleNamespace

    from plant.scenarios import make_rig
    from powerbeam.experiments.analysis import inference_detail
    from powerbeam.experiments.trace import TraceBuilder

    description = make_rig("tracking").describe()
    n, side = 8, 33
    offsets = [(3.0, -2.0), (-1.0, 4.0), (0.0, 0.0), (2.0, 2.0)] * 2
    builder = TraceBuilder(description, n)
    y, x = np.mgrid[0:side, 0:side] - (side - 1) / 2
    for i, (dx, dy) in enumerate(offsets):
        image = np.exp(-((x - dx) ** 2 + (y - dy) ** 2) / 4.0).astype(np.float32)
        frame = SimpleNamespace(sim_time_s=i * 0.1, metric=0.1 * (i + 1), control=np.zeros(2), image=image)
        builder.add(frame, "train" if i < 4 else "inference")
    trace = builder.build()
    np.testing.assert_allclose(trace.centroid, offsets, atol=1e-4)
    run = SimpleNamespace(trace=lambda: trace, summary={})
    detail = inference_detail(run, "x")
    c = np.asarray(offsets[4:])
    jitter = np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1)))
    assert detail["x_inference_centroid_jitter_px"] == pytest.approx(jitter, rel=1e-4)
    assert [detail[f"x_inference_q{q}"] for q in range(1, 5)] == pytest.approx([0.5, 0.6, 0.7, 0.8])
    assert detail["x_inference_lowest"] == pytest.approx(0.5)


@pytest.mark.long
def test_the_transfer_experiment_names_its_seeds_and_runs_trained_networks(out: Path) -> None:
    """Tiny transfer: the numbers name the train seed and each test condition's seed; a test run loads the
    network its train run saved (the same bytes beside its config) and runs in pure inference (no probe)."""
    directory = _ensure(out, "transfer")
    summary = json.loads((directory / "summary.json").read_text())
    numbers = summary["numbers"]
    assert numbers["train_seed"] == 1
    assert numbers["test_seeds"] == {"same": 1, "fresh-a": 1001, "fresh-b": 2001, "cn2": 1001, "wind": 1001}
    for key in ("gradient", "ai"):
        trained = (directory / "runs" / f"{key}-train-s1" / "network.pt").read_bytes()
        for test in ("same", "fresh-a", "cn2"):
            run = directory / "runs" / f"{key}-{test}-s1"
            assert (run / "network.pt").read_bytes() == trained
            assert summary["runs"][f"{key}-{test}-s1"]["exchanges"] == 30  # one APPLY per step: no probes
            assert f"{key}_{test}" in numbers
        assert numbers[f"{key}_fresh-a_over_same"] == pytest.approx(
            numbers[f"{key}_fresh-a"] / numbers[f"{key}_same"] - 1)


def test_a_group_runs_one_point_of_a_sweep_into_the_same_folder(tmp_path: Path) -> None:
    """``--group``: the runs of the named points only (the same specs as in the whole sweep, so the rest resumes
    into the same folder); an unknown group is one line naming the experiment's groups, and nothing starts."""
    whole = runs("fig11", "tiny", 1)
    part = runs("fig11", "tiny", 1, groups=("cn2_5.0e-16-w3.5",))
    assert part and {s.group for s in part} == {"cn2_5.0e-16-w3.5"}
    assert part == [s for s in whole if s.group == "cn2_5.0e-16-w3.5"]
    with pytest.raises(ExperimentError, match="fig11 has no group 'w9'; its groups: cn2_1.5e-15-w3.5, cn2_5.0e-16"):
        runs("fig11", "tiny", 1, groups=("w9",))
    result = invoke("fig11", "--preset", "tiny", "--group", "w9", "--out", str(tmp_path), "--no-progress")
    assert result.exit_code == 1 and "has no group 'w9'" in result.output and "Traceback" not in result.output
    assert not any(tmp_path.iterdir())


@pytest.mark.long
@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_the_analysis_finds_runs_by_role_not_by_name(out: Path, name: str) -> None:
    """Every run renamed to a meaningless name: the experiment's numbers are the same, bit for bit (nothing
    parses a run's name), and equal the summary the experiment wrote."""
    from powerbeam.experiments.analysis import ANALYSES
    from powerbeam.experiments.runner import RunResult

    directory = _ensure(out, name)
    specs = runs(name, "tiny", 1)
    results = {s.name: RunResult(s, json.loads((directory / "runs" / s.name / "summary.json").read_text()),
                                 directory / "runs" / s.name) for s in specs}
    renamed = {f"run{i}": RunResult(replace(r.spec, name=f"run{i}", label="?"), r.summary, r.directory)
               for i, r in enumerate(results.values())}
    numbers = json.dumps(ANALYSES[name](results), sort_keys=True)
    again = json.dumps(ANALYSES[name](renamed), sort_keys=True)
    for i, original in enumerate(results):  # per-run entries are keyed by the run's name: map them back
        again = again.replace(f'"run{i}"', json.dumps(original))
    assert json.loads(again) == json.loads(numbers)
    written = json.loads((directory / "summary.json").read_text())
    assert json.dumps(written["numbers"], sort_keys=True) == numbers


def test_every_run_has_a_role_that_matches_its_controller() -> None:
    """Roles are data the definitions state; they agree with what each run is."""
    for name in EXPERIMENTS:
        for spec in runs(name, "tiny", 1):
            assert isinstance(spec.role, Role)
            expected = {Role.OPEN: {"none"}, Role.FOCUS: {"none"}, Role.SPGD: {"spgd"}, Role.CENTROID: {"centroid"},
                        Role.CLONE: {"ai"}, Role.LEARNER: {"ai"}, Role.COMBINED: {"ai-spgd"},
                        Role.GRADIENT: {"ai-gradient"}}[spec.role]
            assert spec.controller in expected, f"{spec.name}: role {spec.role} with controller {spec.controller}"
            assert (spec.role is Role.CLONE) == (spec.teacher is not None)
            assert (spec.role is Role.FOCUS) == (spec.controller == "none" and bool(spec.settings))
