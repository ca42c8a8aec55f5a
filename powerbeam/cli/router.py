"""``powerbeam router``: run a Zenoh router for multi-host deployments (protocol/router.py)."""

from __future__ import annotations

import signal
import threading

import click
import zenoh

from protocol.router import ZENOH_DEFAULT_LISTEN, run_router
from protocol.session import TransportConfig


@click.command("router")
@click.option("--listen", "listen", multiple=True,
              help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 (repeatable; default: the "
                   f"config file's, else {ZENOH_DEFAULT_LISTEN})")
@click.option("--connect", "connect", multiple=True, help="another router to connect to (repeatable)")
@click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Zenoh JSON5 config file (TLS, access control); --listen/--connect override its endpoints")
def router_command(listen, connect, zenoh_config):
    """Run a Zenoh router until stopped (Ctrl-C): plant, controller and recorder meet through it."""
    stop = threading.Event()

    def handler(signum, _frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    where = ", ".join(listen) or ("the endpoints of " + zenoh_config if zenoh_config else ZENOH_DEFAULT_LISTEN)

    def ready(session: zenoh.Session) -> None:
        click.echo(f"powerbeam router {session.info.zid()} listening on {where}; Ctrl-C to stop", err=True)

    run_router(TransportConfig(mode="router", listen=tuple(listen), connect=tuple(connect), config_file=zenoh_config),
               stop, on_ready=ready)
    click.echo("powerbeam router: stopped", err=True)
