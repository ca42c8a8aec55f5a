"""Generate docs/api.md, the API reference, from the code's docstrings with pdoc's documentation model.

    python3 scripts/api_docs.py           # write docs/api.md
    python3 scripts/api_docs.py --check   # exit 1 (and say so) if docs/api.md is not what the code says

pdoc reads the docstrings of modules, classes and functions and the attribute docstrings under
pydantic fields and dataclass fields (the string literal after a field), which plain ``inspect``
cannot. ``SURFACE`` names the public API; every entry gets its signature, its docstring and a
parameter (or field, or member) table. tests/test_docs.py runs ``--check``, so docs/api.md cannot
drift from the code. For browsing, ``pdoc protocol plant controller recorder powerbeam`` serves the
same docstrings as HTML.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import inspect
import sys
from pathlib import Path

import pdoc.doc
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "api.md"

SURFACE: dict[str, list[str]] = {
    # application
    "powerbeam.config": ["RunConfig", "RunPlant", "RunRecorder", "RunView", "load_run_config",
                         "parse_run_config", "write_run_config", "apply_overrides", "route_settings", "ConfigError"],
    "powerbeam.launcher": ["launch", "LaunchError"],
    "powerbeam.processes": ["ProcessGroup", "Child", "free_ports", "powerbeam_argv"],
    "powerbeam.loop": ["run_inprocess", "LoopResult"],
    "powerbeam.reevaluate": ["reevaluate"],
    "powerbeam.experiments": ["runs", "RunSpec", "Role", "ExperimentError"],
    "powerbeam.experiments.variant": ["Variant"],
    "powerbeam.experiments.experiment": ["run_experiment"],
    "powerbeam.experiments.runner": ["run_spec", "RunResult"],
    "powerbeam.experiments.sweep": ["run_all", "choose_engine", "Engine", "SweepResult"],
    "powerbeam.experiments.estimate": ["estimate", "scheduled_wall"],
    "powerbeam.bench": ["bench_latency"],
    "powerbeam.lab_bench": ["bench_lab"],
    "powerbeam.fakes.camera": ["pattern", "serve"],
    "powerbeam.fakes.instrument": ["FakeInstrument", "Fault", "Event"],
    "powerbeam.soak": ["soak"],
    "powerbeam.view": ["ViewBridge", "ViewConfig", "ViewError", "parse_address", "exposure_warning"],
    "powerbeam.view_client": ["ViewClient", "Logged"],
    "powerbeam.view_bench": ["bench_view"],
    "powerbeam.watchdog_bench": ["bench_watchdog"],
    # protocol
    "protocol.messages": ["Frame", "Command", "CommandKind", "FrameFlag", "TimingMode", "RigDescription",
                          "ChannelSpec", "ImageSpec", "Geometry", "Status", "ControlRequest", "ControlReply"],
    "protocol.codec": ["encode_frame", "decode_frame", "encode_frame_parts", "decode_frame_head",
                       "encode_command", "decode_command",
                       "encode_rig_description", "decode_rig_description", "encode_status", "decode_status"],
    "protocol.errors": ["UserError", "ProtocolError", "MalformedMessage", "VersionMismatch", "ChannelCountMismatch",
                        "ImageShapeMismatch", "NonFiniteValue", "InvalidField"],
    "protocol.keys": ["frame", "command", "info", "status", "alive", "control"],
    "protocol.session": ["TransportConfig", "ZenohMode", "TransportConfigError"],
    "protocol.node": ["Node", "NodeState", "RateMeter", "NodeError"],
    "protocol.files": ["write_json", "write_text"],
    "protocol.status": ["rig_status"],
    "protocol.control": ["ask"],
    "protocol.conformance": ["run_conformance"],
    "protocol.security": ["access_control", "tls", "write_config", "secure"],
    "protocol.router": ["run_router"],
    # plant
    "plant.rig": ["Rig", "RigState", "EmulatedRig", "Measurement", "RigError"],
    "plant.scenarios": ["make_rig", "Scenario", "parse_overrides", "ScenarioError"],
    "plant.tracking": ["TrackingRig", "TrackingConfig"],
    "plant.beam": ["BeamRig", "BeamConfig", "make_beam_rig"],
    "plant.turbulence": ["phase_screen", "InfiniteScreen", "expected_structure_function",
                         "structure_function_theory", "r0_plane", "r0_spherical", "rytov_variance_plane"],
    "plant.propagation": ["AngularSpectrum", "SplitStepPropagator"],
    "plant.fiber_array": ["FiberArray"],
    "plant.pva": ["PhotovoltaicArray", "smooth_strehl"],
    "plant.fft": ["get_backend"],
    "plant.drivers": ["load_driver"],
    "plant.drivers.lab": ["LabRig", "LabConfig"],
    "plant.drivers.calibration": ["LabCalibration", "ChannelCalibration", "ActuatorCalibration", "PvaCalibration",
                                  "PvaMetric"],
    "plant.drivers.genicam": ["GenICamCamera", "CameraSettings", "CameraFrame", "CameraCounters", "PixelFormat",
                              "Acquisition", "CameraError"],
    "plant.drivers.scpi": ["ActuatorInstrument", "LaserInstrument", "ScpiInstrument", "ScpiProfile", "load_profile",
                           "parse_error", "InstrumentError"],
    "plant.core": ["PlantCore", "CommandVerdict"],
    "plant.service": ["PlantService", "PlantServiceConfig", "PlantConfig", "SafeAction"],
    # controller
    "controller.base": ["Controller", "Action", "NullController"],
    "controller.registry": ["build_controller", "controller_info", "ControllerInfo", "ControllerName"],
    "controller.spgd": ["SPGD", "SPGDConfig", "ZernikeSPGD"],
    "controller.hold": ["HoldAfter"],
    "controller.space": ["ControlSpace", "aperture_scale"],
    "controller.perturbation": ["PerturbationSchedule"],
    "controller.zernike": ["zernike_matrix", "ZernikeBasis", "focus_command", "GeometryError"],
    "controller.centroid": ["CentroidTracker", "CentroidConfig"],
    "controller.ai": ["AIController", "AIConfig"],
    "controller.ai.diagnostics": ["Diagnostics"],
    "controller.ai.supervised": ["supervised_fit"],
    "controller.core": ["ControllerCore", "FrameAccounting"],
    "controller.stats": ["RunStats"],
    "controller.service": ["ControllerService", "ControllerServiceConfig", "ControllerSettings"],
    # recorder
    "recorder.writer": ["RecordingWriter", "WriterConfig", "Compression", "Overload"],
    "recorder.service": ["RecorderService", "RecorderServiceConfig", "RecorderSettings"],
    "recorder.reading": ["RecordingScan", "RecordingError"],
    "recorder.replay": ["republish"],
    "recorder.report": ["report"],
    "recorder.recover": ["recover"],
}

LAYERS = [("Application (`powerbeam`)", "powerbeam"), ("Protocol (`protocol`)", "protocol"),
          ("Plant (`plant`)", "plant"), ("Controller (`controller`)", "controller"),
          ("Recorder (`recorder`)", "recorder")]


def cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ").strip()


def first_paragraph(doc: str) -> str:
    return inspect.cleandoc(doc).split("\n\n")[0].replace("\n", " ") if doc else ""


def docstring(doc: str) -> str:
    return inspect.cleandoc(doc) + "\n" if doc else ""


def default_text(value: object) -> str:
    """A default as the reader would write it (no memory addresses: the file must not change per run)."""
    if callable(value) and not isinstance(value, type):
        return getattr(value, "__name__", "a function").replace("<lambda>", "a function")
    return repr(value)


def parameter_table(signature: inspect.Signature) -> list[str]:
    params = [p for p in signature.parameters.values() if p.name not in ("self", "cls")]
    if not params:
        return []
    rows = ["| parameter | type | default |", "| --- | --- | --- |"]
    for p in params:
        kind = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        annotation = "" if p.annotation is p.empty else inspect.formatannotation(p.annotation)
        default = "" if p.default is p.empty else default_text(p.default)
        rows.append(f"| `{kind}{p.name}` | {cell(annotation)} | {cell(default)} |")
    return ["**Parameters**", "", *rows, ""]


def field_table(obj: type, doc: pdoc.doc.Class) -> list[str]:
    rows = ["| field | type | default | description |", "| --- | --- | --- | --- |"]
    variables = {v.name: v for v in doc.members.values() if isinstance(v, pdoc.doc.Variable)}
    if issubclass(obj, BaseModel):
        for name, f in obj.model_fields.items():
            if f.default is PydanticUndefined and f.default_factory is not None:
                default = f"{getattr(f.default_factory, '__name__', 'factory')}()"
            else:
                default = "required" if f.default is PydanticUndefined else repr(f.default)
            text = (variables[name].docstring if name in variables else "") or f.description or ""
            rows.append(f"| `{name}` | {cell(inspect.formatannotation(f.annotation))} | {cell(default)} | "
                        f"{cell(first_paragraph(text))} |")
    else:
        for f in dataclasses.fields(obj):
            if f.default is not dataclasses.MISSING:
                default = repr(f.default)
            elif f.default_factory is not dataclasses.MISSING:
                default = f"{getattr(f.default_factory, '__name__', 'factory')}()"
            else:
                default = "required"
            text = variables[f.name].docstring if f.name in variables else ""
            annotation = f.type if isinstance(f.type, str) else inspect.formatannotation(f.type)
            rows.append(f"| `{f.name}` | {cell(annotation)} | {cell(default)} | {cell(first_paragraph(text))} |")
    return ["**Fields**", "", *rows, ""]


def member_table(obj: type[enum.Enum], doc: pdoc.doc.Class) -> list[str]:
    rows = ["| member | value | meaning |", "| --- | --- | --- |"]
    variables = {v.name: v for v in doc.members.values() if isinstance(v, pdoc.doc.Variable)}
    for member in obj:
        text = variables[member.name].docstring if member.name in variables else ""
        if text == (obj.__doc__ or ""):
            text = ""
        rows.append(f"| `{member.name}` | `{member.value!r}` | {cell(first_paragraph(text))} |")
    return ["**Members**", "", *rows, ""]


def methods(doc: pdoc.doc.Class) -> list[str]:
    out = []
    for m in doc.own_members:
        if isinstance(m, pdoc.doc.Function) and not m.name.startswith("_"):
            sig = str(m.signature_without_self) if m.kind != "staticmethod" else str(m.signature)
            out.append(f"- `{m.name}{sig}`" + (f": {first_paragraph(m.docstring)}" if m.docstring else ""))
        elif isinstance(m, pdoc.doc.Variable) and not m.name.startswith("_") and m.docstring:
            if isinstance(doc.obj, type) and (issubclass(doc.obj, BaseModel | enum.Enum)
                                              or dataclasses.is_dataclass(doc.obj)):
                continue
            out.append(f"- `{m.name}`: {first_paragraph(m.docstring)}")
    return (["**Members**", "", *out, ""]) if out else []


def render_object(module: pdoc.doc.Module, name: str) -> list[str]:
    doc = module.get(name)
    if doc is None:
        raise SystemExit(f"api_docs: {module.fullname}.{name} is not in the code (update SURFACE)")
    obj = doc.obj
    lines = []
    if isinstance(doc, pdoc.doc.Function):
        lines += [f"### `{doc.fullname}`", "", "```python", f"{name}{doc.signature}", "```", ""]
        lines += [docstring(doc.docstring), *parameter_table(inspect.signature(obj))]
    elif isinstance(doc, pdoc.doc.Class):
        bases = ", ".join(b[2] for b in doc.bases if not b[1].startswith("_"))
        lines += [f"### `{doc.fullname}`" + (f" ({cell(bases)})" if bases else ""), ""]
        lines.append(docstring(doc.docstring))
        if isinstance(obj, type) and issubclass(obj, enum.Enum):
            lines += member_table(obj, doc)
        elif isinstance(obj, type) and (issubclass(obj, BaseModel) or dataclasses.is_dataclass(obj)):
            lines += field_table(obj, doc)
            lines += methods(doc)
        else:
            init = doc.get("__init__")
            if init is not None and isinstance(init, pdoc.doc.Function) and init.taken_from[0] == doc.modulename:
                lines += ["```python", f"{name}{init.signature_without_self}", "```", ""]
                lines += parameter_table(inspect.signature(obj.__init__))
            lines += methods(doc)
    else:
        lines += [f"### `{doc.fullname}`", "", docstring(doc.docstring)]
    return lines


def render() -> str:
    out = ["# powerbeam Python API", "",
           "Generated from the code's docstrings by `python3 scripts/api_docs.py` (pdoc's documentation "
           "model); do not edit by hand: tests/test_docs.py fails when this file is not what the code says. "
           "Four libraries (`protocol`, `plant`, `controller`, `recorder`) and the application `powerbeam` "
           "that joins them ([architecture.md](architecture.md)); the CLI is in the README.", ""]
    out.append("## Contents")
    out.append("")
    for title, package in LAYERS:
        names = [m for m in SURFACE if m.split(".")[0] == package]
        out.append(f"- {title}: " + ", ".join(f"`{m}`" for m in names))
    out.append("")
    for title, package in LAYERS:
        out += [f"## {title}", ""]
        for module_name in (m for m in SURFACE if m.split(".")[0] == package):
            module = pdoc.doc.Module.from_name(module_name)
            out += [f"## `{module_name}`", "", docstring(module.docstring)]
            for name in SURFACE[module_name]:
                out += render_object(module, name)
    text = "\n".join(out)
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text.rstrip() + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with docs/api.md instead of writing it")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print("docs/api.md is not what the code's docstrings say: run python3 scripts/api_docs.py",
                  file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)} ({len(text.splitlines())} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
