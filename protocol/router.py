"""A Zenoh router run from the package: the meeting point of a multi-host deployment (docs/hardware.md, 6.2).

Plant, controller and recorder connect to the router (as clients, or as peers) instead of
to each other, so each host needs one known endpoint only. The router forwards every key;
with the rig's access-control block (protocol/security.py) it also enforces the roles.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from protocol.session import TransportConfig, ZenohMode

ZENOH_DEFAULT_LISTEN = "tcp/[::]:7447"
"""Where a Zenoh router listens when neither the flags nor the config file name an endpoint."""


def run_router(transport: TransportConfig, stop: threading.Event,
               on_ready: Callable[[zenoh.Session], None] | None = None) -> None:
    """Open ``transport`` as a router session, call ``on_ready``, serve until ``stop`` is set, then close cleanly."""
    session = transport.model_copy(update={"mode": ZenohMode.ROUTER}).open()
    try:
        if on_ready is not None:
            on_ready(session)
        # A timed wait keeps the main thread responsive to signals on every platform.
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
