"""The typed configuration path (powerbeam.config): RunConfig files, overrides, the services' --config,
and an experiment run re-run over Zenoh from its own config.toml, frame for frame."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from controller.registry import CONTROLLERS, ControllerName, build_controller
from plant.scenarios import SCENARIOS, Scenario, make_rig
from powerbeam.config import (
    ConfigError,
    RunConfig,
    apply_overrides,
    load_run_config,
    parse_run_config,
    route_settings,
    write_run_config,
)
from powerbeam.experiments import runs
from powerbeam.experiments.runner import RECORDING, run_spec
from powerbeam.loop import run_inprocess
from protocol.codec import decode_frame
from protocol.messages import CommandKind
from recorder.reading import RecordingScan
from tests.helpers import ENTRY as POWERBEAM


def example() -> RunConfig:
    return parse_run_config({
        "rig": "lab", "seed": 5, "timeout_s": 30,
        "plant": {"scenario": "beam", "preset": "fast", "settings": {"cn2": 1.5e-15, "wind_speed_m_s": 3.5}},
        "controller": {"name": "ai", "exchanges": 120, "train_exchanges": 80, "duration_s": 9.5,
                       "settings": {"space": "channels", "channel_scale": [1.0, 0.1 + 0.2, 2 / 3]}},
        "recorder": {"writer": {"compression": "zstd", "rotate_bytes": 50_000_000}},
    })


def test_a_run_config_composes_the_services_own_settings() -> None:
    """One model per service: a RunConfig's controller and recorder sections are the libraries' settings, which
    the service configs extend under the same field names, so a section passes to its service unrenamed."""
    from controller.service import ControllerServiceConfig, ControllerSettings
    from protocol.session import TransportConfig
    from recorder.service import RecorderServiceConfig, RecorderSettings

    config = example()
    assert type(config.controller) is ControllerSettings and issubclass(ControllerServiceConfig, ControllerSettings)
    assert isinstance(config.recorder, RecorderSettings) and issubclass(RecorderServiceConfig, RecorderSettings)
    service = config.controller_config(TransportConfig())
    assert {k: getattr(service, k) for k in ControllerSettings.model_fields} == dict(config.controller)
    assert config.recorder_config(TransportConfig()).writer == config.recorder.writer


def test_the_first_layouts_are_read_as_they_were_meant(tmp_path: Path) -> None:
    """A run config of the first layout (recorder ``out``, ``compression``, ``rotate_mb``; ``exchanges = 0`` for
    unbounded) and a controller service config of the first names (``controller``, ``overrides``,
    ``load_path``) read as the current ones; an unbounded run survives TOML, which has no null."""
    from controller.service import ControllerServiceConfig

    old = tmp_path / "old.toml"
    old.write_text('[controller]\nname = "spgd"\nexchanges = 0\nduration_s = 2.0\n'
                   '[recorder]\nout = "x.mcap"\ncompression = "zstd"\nrotate_mb = 50\n')
    config = load_run_config(old)
    assert config == parse_run_config({
        "controller": {"name": "spgd", "exchanges": None, "duration_s": 2.0},
        "recorder": {"path": "x.mcap", "writer": {"compression": "zstd", "rotate_bytes": 50_000_000}}})
    assert load_run_config(write_run_config(config, tmp_path / "again.toml")) == config
    service = ControllerServiceConfig.model_validate(
        {"controller": "ai", "overrides": {"space": "channels"}, "load_path": "/n.pt", "exchanges": 5})
    assert (service.name, service.settings, service.load) == ("ai", {"space": "channels"}, "/n.pt")
    with pytest.raises(ConfigError, match="rotate_mb"):
        parse_run_config({"recorder": {"rotate_mb": -1}})


def test_enums_name_every_registered_scenario_and_controller() -> None:
    assert {s.value for s in Scenario} == set(SCENARIOS)
    assert {c.value for c in ControllerName} == set(CONTROLLERS)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_a_file_round_trips_exactly(tmp_path: Path, suffix: str) -> None:
    config = example()
    path = write_run_config(config, tmp_path / f"run{suffix}")
    back = load_run_config(path)
    assert back == config
    # Floats survive bit for bit (repr in both formats), nested lists too.
    assert back.controller.settings["channel_scale"][1] == 0.1 + 0.2


def test_a_none_setting_needs_json(tmp_path: Path) -> None:
    config = apply_overrides(example(), {}, {"controller": {"output_bound": None}})
    with pytest.raises(ConfigError, match="TOML cannot hold"):
        write_run_config(config, tmp_path / "run.toml")
    assert load_run_config(write_run_config(config, tmp_path / "run.json")) == config


@pytest.mark.parametrize("text, message", [
    ("[plant]\nscenario = 'moon'\n", "plant.scenario"),
    ("[controller]\nexchangez = 3\n", "controller.exchangez"),
    ("seed = -1\n", "seed"),
    ("[controller\n", "not valid TOML"),
    ("[controller]\nname = 'ai'\nload = 'missing.pt'\n", "controller.load: no such file"),
])
def test_a_bad_file_is_one_clear_error(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_run_config(path)


def test_relative_paths_in_a_file_are_relative_to_it(tmp_path: Path) -> None:
    (tmp_path / "net.pt").write_bytes(b"x")
    (tmp_path / "run.toml").write_text("[controller]\nname = 'ai'\nload = 'net.pt'\nsave = 'out/net2.pt'\n")
    config = load_run_config(tmp_path / "run.toml")
    assert config.controller.load == str(tmp_path / "net.pt")
    assert config.controller.save == str(tmp_path / "out" / "net2.pt")


def test_overrides_and_set_are_routed_in_one_place() -> None:
    config = apply_overrides(example(), {"controller.exchanges": 7, "seed": 2},
                             route_settings(["plant.cn2=2e-15", "controller.space=\"zernike\"", "plant.grid=128"]))
    assert config.controller.exchanges == 7 and config.seed == 2
    assert config.plant.settings == {"cn2": 2e-15, "wind_speed_m_s": 3.5, "grid": 128}
    assert config.controller.settings["space"] == "zernike"
    with pytest.raises(ConfigError, match="must start with plant. or controller."):
        route_settings(["recorder.out=x"])
    with pytest.raises(ConfigError, match="unknown run config field"):
        apply_overrides(example(), {"plant.colour": 1})
    with pytest.raises(ConfigError, match="controller.exchanges"):
        apply_overrides(example(), {"controller.exchanges": -1})


def test_each_service_gets_its_part() -> None:
    from protocol.session import TransportConfig

    config = example()
    t = TransportConfig(listen=("tcp/127.0.0.1:1",))
    plant = config.plant_config(t)
    assert (plant.scenario, plant.seed, plant.service.rig, plant.settings["cn2"]) == ("beam", 5, "lab", 1.5e-15)
    ctrl = config.controller_config(t, "s.json")
    assert ctrl.overrides()["train_exchanges"] == 80 and ctrl.exchanges == 120 and ctrl.duration_s == 9.5
    rec = config.recorder_config(t)
    assert rec.writer.compression == "zstd" and rec.writer.rotate_bytes == 50_000_000
    assert parse_run_config(rec.run_config) == config  # the recording's metadata is the whole RunConfig


@pytest.mark.parametrize("threads", ["zenoh", "shared"])
def test_zenoh_threads_reach_every_process(tmp_path: Path, threads: str) -> None:
    from powerbeam.launcher import launch

    config = apply_overrides(RunConfig(), {"zenoh_threads": threads, "controller.exchanges": 20,
                                           "recorder.enabled": False})
    launch(config, workdir=str(tmp_path))
    plant = json.loads((tmp_path / "plant.json").read_text())["service"]["transport"]
    controller = json.loads((tmp_path / "controller.json").read_text())["transport"]
    assert plant["threads"] == controller["threads"] == threads


def test_spgd_hold_after_holds_the_last_applied_control() -> None:
    def commands(settings: dict) -> list:
        rig = make_rig("tracking", seed=1)
        controller = build_controller("spgd", rig.describe(), settings, seed=1)
        return run_inprocess(rig, controller, 100, keep_frames=True).commands

    held, free = commands({"hold_after": 41}), commands({})
    # The first command is the start; exchange n answers frame n. Identical to free SPGD up to the 41st
    # exchange's answer (an APPLY: a pending probe is answered first), then that control as APPLY for ever.
    assert all(np.array_equal(a.control, b.control) and a.kind == b.kind for a, b in zip(held[:42], free[:42],
                                                                                          strict=True))
    assert free[41].kind is CommandKind.MEASURE and free[42].kind is CommandKind.APPLY
    last = held[42].control
    assert np.array_equal(last, free[42].control)  # the control SPGD applied, never a probe
    assert all(c.kind is CommandKind.APPLY and np.array_equal(c.control, last) for c in held[42:])
    assert not np.array_equal(free[-1].control, last)


def test_service_config_conflicts_with_other_flags(tmp_path: Path) -> None:
    path = tmp_path / "plant.json"
    path.write_text(json.dumps({"scenario": "tracking"}))
    out = subprocess.run([*POWERBEAM, "plant", "--config", str(path), "--seed", "3"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "cannot be combined with --seed" in out.stderr
    path.write_text(json.dumps({"scenario": "tracking", "service": {"mode": "sometimes"}}))
    out = subprocess.run([*POWERBEAM, "plant", "--config", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "service.mode" in out.stderr and "Traceback" not in out.stderr


def _frames(path: Path) -> list[tuple]:
    out = []
    for message in RecordingScan(path).messages(["*/frame"]):
        f = decode_frame(message.data)
        out.append((f.seq, f.command_seq, f.sim_time_s, f.metric, f.flags, f.image.tobytes(), f.control.tobytes()))
    return out


@pytest.mark.hil
def test_an_experiment_run_reruns_over_zenoh_from_its_config(tmp_path: Path) -> None:
    """Figure 10's soft AI run (tiny preset: 40 training steps, 40 of inference, K = 57) in process, then
    ``powerbeam run --config <run>/config.toml``: the same frames, bit for bit."""
    spec = next(s for s in runs("fig10", "tiny", 1) if s.name.startswith("ai-soft"))
    result = run_spec(spec, tmp_path / "runs", progress=False)
    config_path = result.directory / "config.toml"
    config = load_run_config(config_path)
    assert config.controller.name == "ai" and config.controller.train_exchanges == spec.train_exchanges
    assert config.controller.settings["channel_scale"] == "aperture"
    out = subprocess.run([*POWERBEAM, "run", "--config", str(config_path), "--out", str(tmp_path / "again.mcap"),
                          "--json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert [p["name"] for p in summary["phases"]] == ["train", "inference"]
    ours, theirs = _frames(result.directory / RECORDING), _frames(tmp_path / "again.mcap")
    assert len(ours) == spec.exchanges and len(theirs) == spec.exchanges
    assert ours == theirs


@pytest.mark.hil
def test_a_driver_plant_runs_from_a_config_file(tmp_path: Path) -> None:
    """``powerbeam run --config`` starts a hardware driver's plant (the example MOPA driver) instead of a
    scenario, and a bad driver setting is one line."""
    path = tmp_path / "mopa.toml"
    path.write_text('[plant]\ndriver = "plant.drivers.example_mopa:ExampleMopaRig"\n[plant.settings]\nrings = 1\n'
                    '[controller]\nexchanges = 200\n[recorder]\nenabled = false\n')
    out = subprocess.run(POWERBEAM + ["run", "--config", str(path), "--json"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["scenario"] == "example_mopa" and summary["exchanges"] == 200
    bad = subprocess.run(POWERBEAM + ["run", "--config", str(path), "--set", "plant.rings=9"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 1 and "invalid settings" in bad.stderr and "Traceback" not in bad.stderr
