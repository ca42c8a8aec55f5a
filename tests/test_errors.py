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
