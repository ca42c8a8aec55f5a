"""Click options and helpers shared by the CLI verbs: the link (rig, transport, parent), waiting, ``--config``.

``@transport_options(...)`` adds ``--rig``, ``--listen``, ``--connect``, ``--zenoh-config``, ``--zenoh-mode``,
``--zenoh-threads`` and the hidden ``--parent-pid`` and hands the verb one :class:`Link`; ``@wait_options``
adds ``--spin-us`` and ``--cpu`` and hands it one :class:`~protocol.session.WaitConfig` as ``wait``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import click
from click.core import ParameterSource
from pydantic import BaseModel

from powerbeam.config import ConfigError, read_config_file
from protocol.session import TransportConfig, WaitConfig, ZenohThreads
from protocol.settings import validate_settings

PRESENTATION = ("config_path", "parent_pid", "quiet", "as_json")
"""Options that may go with ``--config``: they choose how a service prints, not what it does."""


@dataclass(frozen=True)
class Link:
    """Where a verb is on the network: the rig's name, its Zenoh transport, the parent process it watches."""

    rig: str
    transport: TransportConfig
    parent_pid: int | None = None


def transport_options(default_listen: tuple[str, ...] = (), default_connect: tuple[str, ...] = (),
                      listen_flag: str = "--listen"):
    """Click options shared by every networked verb; the verb receives them as one ``link: Link``.

    ``listen_flag`` names the Zenoh listen option (``powerbeam view`` keeps ``--listen`` for its WebSocket)."""

    def decorate(fn):
        @functools.wraps(fn)
        def verb(*args, rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads, parent_pid, **kwargs):
            link = Link(rig, make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads), parent_pid)
            return fn(*args, link=link, **kwargs)

        verb = click.option("--parent-pid", type=int, default=None, hidden=True)(verb)
        verb = zenoh_threads_option("this process")(verb)
        verb = click.option("--zenoh-mode", type=click.Choice(["peer", "client", "router"]), default="peer",
                            show_default=True, help="Zenoh session mode")(verb)
        verb = click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False), default=None,
                            help="Zenoh JSON5 config file (endpoints, TLS, access control); flags below override "
                                 "it")(verb)
        verb = click.option("--connect", "connect", multiple=True, default=default_connect, show_default=True,
                            help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")(verb)
        verb = click.option(listen_flag, "listen", multiple=True, default=default_listen, show_default=True,
                            help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")(verb)
        return click.option("--rig", default="sim", show_default=True,
                            help="rig name: keys are powerbeam/<rig>/...")(verb)

    return decorate


def zenoh_threads_option(where: str):
    """``--zenoh-threads shared|zenoh`` (protocol.session.ZenohThreads) for the processes ``where`` names."""
    return click.option("--zenoh-threads", type=click.Choice([t.value for t in ZenohThreads]),
                        default=ZenohThreads.SHARED.value, show_default=True,
                        help=f"Zenoh's threads in {where}: one shared worker, or Zenoh's defaults "
                             "(ZENOH_RUNTIME, when set, wins)")


def make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads=ZenohThreads.SHARED) -> TransportConfig:
    return TransportConfig(mode=zenoh_mode, listen=tuple(listen), connect=tuple(connect), config_file=zenoh_config,
                           threads=zenoh_threads)


def wait_options(fn):
    """``--spin-us US`` and ``--cpu N`` (protocol.session.WaitConfig: how a loop waits for its samples); the verb
    receives them as one ``wait: WaitConfig``."""

    @functools.wraps(fn)
    def verb(*args, spin_us, cpus, **kwargs):
        return fn(*args, wait=make_wait(spin_us, cpus), **kwargs)

    verb = click.option("--cpu", "cpus", type=click.IntRange(min=0), multiple=True,
                        help="pin the process to this CPU (repeatable; default: the OS decides)")(verb)
    return click.option("--spin-us", type=click.FloatRange(min=0), default=0.0, show_default=True,
                        help="spin on try_recv for up to this many microseconds before blocking (0: block)")(verb)


def make_wait(spin_us: float, cpus) -> WaitConfig:
    return WaitConfig(spin_us=spin_us, cpus=tuple(cpus))


def train_exchanges_option(fn):
    """``--train-exchanges N`` (``--train-iterations``, its old name): learning controllers train for N exchanges,
    then infer (``powerbeam controller`` and ``powerbeam run``)."""
    return click.option("--train-exchanges", "--train-iterations", "train_exchanges", type=click.IntRange(min=0),
                        default=None, help="learning controllers: train for this many exchanges, then inference "
                        "only")(fn)


def node_option(default: str):
    """``--node NAME``: a service's node name, which names its liveliness token and status key."""
    return click.option("--node", default=default, show_default=True, help="node name (liveliness and status keys)")


def summary_options(what: str, quiet: str = "print nothing (use with --summary)"):
    """``--summary FILE`` (``what`` as JSON, written on exit), ``--json`` (print it as JSON) and ``--quiet``: how a
    service reports when it ends."""

    def decorate(fn):
        fn = click.option("--quiet", is_flag=True, help=quiet)(fn)
        fn = click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")(fn)
        return click.option("--summary", "summary_path", type=click.Path(dir_okay=False), default=None,
                            help=f"write {what} as JSON to this file on exit")(fn)

    return decorate


def config_option(what: str):
    """``--config FILE``: the service's whole configuration as JSON (what ``powerbeam run`` writes)."""
    return click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
                        help=f"the {what} configuration as a JSON (or TOML) file ({what} model in docs/api.md); "
                             "no other option but --json/--quiet may be given with it")


def service_model(ctx: click.Context, model: type[BaseModel], path: str) -> BaseModel:
    """The ``model`` in ``path``; a UsageError if other options were given with ``--config``."""
    given = [p for p in ctx.command.params if p.name not in PRESENTATION
             and ctx.get_parameter_source(p.name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)]
    if given:
        names = ", ".join("/".join(p.opts) for p in given)
        raise click.UsageError(f"--config gives the whole configuration; it cannot be combined with {names}")
    return validate_settings(model, read_config_file(path), str(Path(path)), ConfigError)
