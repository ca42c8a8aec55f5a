"""``powerbeam fake camera|instrument``: the lab's fakes (powerbeam/fakes/) as services, to try the LabRig without
hardware."""

from __future__ import annotations

import signal
import threading

import click

from powerbeam.fakes.camera import SERIAL, serve
from powerbeam.fakes.instrument import FakeInstrument


@click.group("fake")
def fake_group() -> None:
    """Fakes that speak the real protocols (GigE Vision, SCPI over TCP), for tests and demos (docs/hardware.md)."""


@fake_group.command("instrument")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", type=click.IntRange(0, 65535), default=5025, show_default=True)
@click.option("--channels", type=click.IntRange(min=1), required=True, help="K, the channels of the voltage source")
@click.option("--volts", type=(float, float), default=(-10.0, 10.0), show_default=True, help="its range")
@click.option("--watchdog-s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="switch output and emission off when nothing arrived for this long")
def instrument_command(host: str, port: int, channels: int, volts: tuple[float, float],
                       watchdog_s: float | None) -> None:
    """Serve a fake SCPI instrument (voltage source + laser, the default profile) until Ctrl-C."""
    fake = FakeInstrument(channels, host=host, port=port, volts_min=volts[0], volts_max=volts[1],
                          watchdog_s=watchdog_s)
    try:
        fake.start()
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"ready {fake.resource}", flush=True)
    stop.wait()
    fake.stop()



@fake_group.command("camera")
@click.option("--address", default="127.0.0.1", show_default=True, help="an address of this host to serve on")
@click.option("--trigger-hz", default=2000.0, show_default=True, help="software-trigger poll rate")
@click.option("--lost-ratio", default=0.0, show_default=True, type=click.FloatRange(0, 1),
              help="fraction of GVSP packets dropped")
@click.option("--serial", default=SERIAL, show_default=True)
def camera_command(address: str, trigger_hz: float, lost_ratio: float, serial: str) -> None:
    """Serve a fake GigE Vision camera (Aravis's GvFakeCamera) until Ctrl-C."""
    serve(address, trigger_hz, lost_ratio, serial)
