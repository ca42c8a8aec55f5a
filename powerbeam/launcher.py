"""``powerbeam run``: plant, controller (recorder, live view) as separate OS processes.

The launcher picks free loopback ports (outside the kernel's ephemeral range:
:func:`free_ports`), hands every service its configuration (powerbeam.config.RunConfig's
per-service model) as a file, starts it as a child process in Zenoh peer mode with
explicit endpoints and multicast scouting off, lets the controller gate the loop on the
liveliness of the others, waits for the controller's summary, stops the rest cleanly,
and reports any child that failed by name with the last line it printed. The live view is the one child
whose exit does not stop the run: its summary, or how it failed, is the summary's ``view``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from powerbeam.config import RunConfig
from powerbeam.processes import Child, LaunchError, ProcessGroup, bind_error, free_port, free_ports, powerbeam_argv
from powerbeam.view import ViewConfig
from protocol.session import TransportConfig

__all__ = ["Child", "LaunchError", "free_port", "free_ports", "launch", "powerbeam_argv"]


def launch(config: RunConfig, *, workdir: str | None = None, on_start=None) -> dict:
    """Run plant, controller (and recorder) of ``config`` as child processes; return the controller's summary.

    Each child gets its service's frozen model as a JSON file in ``workdir`` (``plant.json``,
    ``controller.json``, ``recorder.json``: ``powerbeam plant --config plant.json``), next to its log.
    Raises :class:`LaunchError` if a child fails or the run exceeds ``config.timeout_s``. Without a
    ``workdir`` they go to a temporary folder that is removed after a successful run and kept, named in the
    error, after a failed one (``summary["logs"]`` names ``workdir`` when one was given).
    """
    tmp = Path(workdir or tempfile.mkdtemp(prefix="powerbeam-run-"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        summary = _launch(config, tmp, on_start)
    except LaunchError as exc:
        if workdir is None:
            raise LaunchError(f"{exc} (logs in {tmp})") from None
        raise
    if workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        summary["logs"] = str(tmp)
    return summary


def _launch(config: RunConfig, tmp: Path, on_start) -> dict:
    plant_ep, controller_ep, recorder_ep, view_ep = (f"tcp/127.0.0.1:{port}" for port in free_ports(4))
    summary_path = tmp / "summary.json"
    recording_path = tmp / "recording.json"
    view_path = tmp / "view-summary.json"
    record = config.recorder.enabled

    def transport(listen: str, *connect: str) -> TransportConfig:
        return TransportConfig(listen=(listen,), connect=connect, config_file=config.zenoh_config,
                               threads=config.zenoh_threads)

    models = {"plant": config.plant_config(transport(plant_ep)),
              "controller": config.controller_config(transport(controller_ep, plant_ep), str(summary_path),
                                                     wait_for=("recorder",) if record else ())}
    if record:
        models["recorder"] = config.recorder_config(transport(recorder_ep, plant_ep, controller_ep),
                                                    str(recording_path), expect=("plant", "controller"))
    if config.view.enabled:
        models["view"] = config.view_config(transport(view_ep, plant_ep, controller_ep), str(view_path))
        _check_bindable(models["view"])
    # Controller first (it may still be publishing), then the plant, the recorder (it drains), the view last.
    with ProcessGroup(tmp, stop_order=("controller", "plant", "recorder", "view"),
                      stop_timeouts={"recorder": 10.0}) as group:
        for name, model in models.items():
            path = tmp / f"{name}.json"
            path.write_text(model.model_dump_json(indent=2))
            group.powerbeam(name, name if name != "recorder" else "record", "--config", str(path),
                            "--parent-pid", str(os.getpid()), *(["--quiet"] if name in ("controller", "view") else []),
                            optional=name == "view")
        if on_start:
            on_start(group.children)
        controller = next(c for c in group.children if c.name == "controller")
        group.wait_for(controller, config.timeout_s)
        recorder = next((c for c in group.children if c.name == "recorder"), None)
        view = next((c for c in group.children if c.name == "view"), None)
    summary = json.loads(summary_path.read_text())
    if view is not None:
        summary["view"] = (json.loads(view_path.read_text()) if view.poll() == 0 and view_path.exists() else
                           {"failed": f"exit {view.poll()}: {view.last_words() or 'no output'}"})
    if record:
        if recorder.poll() != 0 or not recording_path.exists():
            raise LaunchError(f"recorder failed (exit {recorder.poll()}): {recorder.last_words() or 'no output'}")
        summary["recording"] = json.loads(recording_path.read_text())
    return summary


def _check_bindable(view: ViewConfig) -> None:
    """A view address in use fails the run at once, before any process starts (the view may still fail later,
    and then the loop goes on without it)."""
    # SO_REUSEADDR as the view's server sets it: a port a previous view left in TIME_WAIT is free for it.
    exc = bind_error(view.port, view.host, reuse=True)
    if exc is not None:
        raise LaunchError(f"view: cannot listen on {view.host}:{view.port}: {exc.strerror or exc}")
