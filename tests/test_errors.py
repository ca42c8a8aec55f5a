"""One base for every user-facing error (protocol.errors.UserError): the CLI reports it as one line."""

from __future__ import annotations

import pytest

from controller.registry import ControllerConfigError
from controller.space import SpaceError
from controller.zernike import GeometryError
from plant.propagation import SamplingError
from plant.rig import RigError
from plant.scenarios import ScenarioError
from powerbeam.cli import main
from powerbeam.experiments.spec import ExperimentError
from powerbeam.launcher import LaunchError
from protocol.errors import ProtocolError, UserError
from protocol.node import NodeError
from protocol.security import SecurityConfigError
from protocol.session import TransportConfigError
from recorder.reading import RecordingError
from tests.helpers import assert_one_line

USER_ERRORS = (ProtocolError, SecurityConfigError, TransportConfigError, NodeError, SamplingError, ScenarioError,
               RigError, SpaceError, ControllerConfigError, GeometryError, RecordingError, LaunchError,
               ExperimentError)


@pytest.mark.parametrize("error", USER_ERRORS, ids=lambda e: e.__name__)
def test_every_user_error_derives_from_the_one_base(error) -> None:
    assert issubclass(error, UserError)


def test_the_cli_reports_a_user_error_in_one_line(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["report", str(tmp_path / "missing.mcap")])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1
    assert err.startswith("powerbeam: error: ") and err.count("\n") == 1 and "Traceback" not in err


CONFIG_ERRORS = [
    (["run", "--set", "plant.beta1=-1"], "beta1"),
    (["run", "--set", "controller.a_gamma=x"], "a_gamma"),
    (["run", "--set", "nonsense"], "must start with plant."),
    (["run", "--scenario", "moon"], "moon"),
    (["run", "--iterations", "0"], "exchanges"),
    (["plant", "--set", "grid=3"], "grid"),
    (["run", "--scenario", "beam", "--set", "plant.grid_size=64"], "grid pixels"),
    (["run", "--scenario", "beam", "--set", "plant.cn2=1e-12"], "cn2"),
    (["run", "--controller", "ai", "--set", "controller.window=0"], "window"),
]
"""Refused while the configuration is checked, before any service or session starts (the console script on
the first of them, and errors of running services, as processes: tests/test_cli.py)."""


@pytest.mark.parametrize(("args", "text"), CONFIG_ERRORS)
def test_config_errors_are_one_line(capsys, args: list[str], text: str) -> None:
    """The console entry point (what the console script calls): a non-zero exit, one line, no traceback."""
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code not in (0, None)
    assert_one_line(capsys.readouterr().err, text)
