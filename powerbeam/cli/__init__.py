"""The ``powerbeam`` console command: the root group, one module per verb, and the entry point.

Each verb is a click command in its own module here (``run.py``, ``controller.py``, ``plant.py``, ``record.py``,
``replay.py``, ``report.py``, ``recover.py``, ``status.py``, ``control.py``, ``bench.py``, ``soak.py``,
``conformance.py``, ``router.py``, ``security.py``, ``experiment.py``, ``fake.py``, ``view.py``); the options they
share are in ``options.py``. User errors print one line and exit non-zero; tracebacks are for bugs only.
"""

from __future__ import annotations

import sys

import click

from powerbeam.cli.bench import bench_group
from powerbeam.cli.conformance import conformance_command
from powerbeam.cli.control import control_command
from powerbeam.cli.controller import controller_command
from powerbeam.cli.experiment import experiment_command
from powerbeam.cli.fake import fake_group
from powerbeam.cli.plant import plant_command
from powerbeam.cli.record import record_command
from powerbeam.cli.recover import recover_command
from powerbeam.cli.replay import replay_command
from powerbeam.cli.report import report_command
from powerbeam.cli.router import router_command
from powerbeam.cli.run import run_command
from powerbeam.cli.security import security_group
from powerbeam.cli.soak import soak_command
from powerbeam.cli.status import status_command
from powerbeam.cli.view import view_command
from protocol.errors import UserError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="powerbeam")
def cli() -> None:
    """powerbeam: hardware-in-the-loop adaptive laser power beaming over Zenoh.

    Run `powerbeam run` for the default scenario (plant and SPGD controller as
    separate processes on loopback), or start `powerbeam plant` and
    `powerbeam controller` yourself, on one machine or several.
    """


for _command in (plant_command, controller_command, status_command, soak_command, control_command, run_command,
                 record_command, replay_command, report_command, recover_command, bench_group, conformance_command,
                 router_command, security_group, experiment_command, fake_group, view_command):
    cli.add_command(_command)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: click parsing plus one-line reports of user errors."""
    try:
        cli.main(args=argv, prog_name="powerbeam", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("powerbeam: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except UserError as exc:  # every package's user-facing errors (protocol.errors.UserError)
        click.echo(f"powerbeam: error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("powerbeam: interrupted", err=True)
        sys.exit(130)
