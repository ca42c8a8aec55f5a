"""``powerbeam experiment NAME``: the paper's figures 6, 8-11 (section 3) run in process, recorded and plotted.

Registered in powerbeam/cli/__init__.py. User errors
(unknown experiment or preset, no CUDA, bad settings) print one line and exit 1.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from powerbeam.experiments.definitions import CONDITIONINGS, EXPERIMENTS, PRESETS, PROBES
from powerbeam.experiments.spec import ExperimentError
from powerbeam.experiments.variant import Variant

NAMES = (*EXPERIMENTS, "all")


def _user_errors() -> tuple[type[Exception], ...]:
    from controller.registry import ControllerConfigError
    from plant.scenarios import ScenarioError
    from recorder.reading import RecordingError

    return ExperimentError, ScenarioError, ControllerConfigError, RecordingError


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def _engine_text(cluster: dict) -> str:
    from powerbeam.experiments.sweep import EngineKind  # not at import: `powerbeam --help` need not load the runner

    if cluster["engine"] == EngineKind.LOCAL:
        return "this process"
    if cluster["nodes"] is None:
        return "nothing (every run was finished before)"
    return f"Ray ({cluster['address']}, {cluster['nodes_used']} of {len(cluster['nodes'])} node(s) ran runs)"


def format_numbers(summary: dict) -> str:
    """A few lines: the experiment's numbers next to the paper's statements."""
    lines = [f"{summary['experiment']} ({summary['preset']}): {summary['title']}",
             f"  runs {len(summary['runs'])} ({summary['resumed_runs']} resumed), {summary['runs_wall_s']:.0f} s of "
             f"runs, {summary['elapsed_s']:.0f} s elapsed on {_engine_text(summary['cluster'])}; figures "
             f"{', '.join(summary['figures'])}"]
    numbers = summary["numbers"]
    if summary["experiment"] == "fig11":
        for p in numbers["points"]:
            extra = "".join(f", {label} {_fmt(p[key])}" for key, label in (
                ("focus", "focus"), ("ai_spgd_train", "AI+SPGD train"), ("ai_spgd_inference", "AI+SPGD inference"),
                ("clone_inference", "SPGD clone inference")) if key in p)
            lines.append(f"  Cn2 {p['cn2']:.1e} wind {p['wind_m_s']:g}: none {_fmt(p['none'])}, SPGD {_fmt(p['spgd'])}"
                         f", AI train {_fmt(p['ai_train'])}, AI inference {_fmt(p['ai_inference'])}{extra}")
    elif summary["experiment"] == "fig6":
        for group, g in numbers["groups"].items():
            lines.append(f"  {group}: training {_fmt(g['train'])}, inference {_fmt(g['inference'])}")
    else:
        ranges = numbers.get("ranges", {})
        for key, value in numbers.items():
            if not isinstance(value, dict | list):
                spread = ranges.get(key)
                lines.append(f"  {key}: {_fmt(value)}" + (f" ({_fmt(spread['min'])}..{_fmt(spread['max'])})"
                                                           if spread else ""))
    for key, value in summary["paper"].items():
        lines.append(f"  paper {key}: {value}")
    return "\n".join(lines)


def variant_options(fn):
    """The options that make a :class:`~powerbeam.experiments.variant.Variant`; the verb receives one ``variant``."""

    @functools.wraps(fn)
    def verb(*args, preset, seed, seeds, conditioning, train_factor, probes, ai_items, groups, **kwargs):
        from plant.scenarios import parse_overrides

        try:
            ai_settings = parse_overrides(ai_items)  # their names and values: checked by definitions.runs
        except _user_errors() as exc:
            raise click.ClickException(str(exc)) from None
        variant = Variant(preset=preset, seed=seed, seeds=seeds, conditioning=conditioning, train_factor=train_factor,
                          probes=probes, ai_settings=ai_settings, groups=tuple(groups) or None)
        return fn(*args, variant=variant, **kwargs)

    options = [
        click.option("--preset", default="fast", show_default=True, help=f"{' | '.join(PRESETS)}"),
        click.option("--seed", type=int, default=1, show_default=True,
                     help="first seed (screens, perturbations, weights)"),
        click.option("--seeds", type=int, default=1, show_default=True,
                     help="seeds --seed .. --seed + N - 1 (figures 8-11; the numbers are means with ranges)"),
        click.option("--conditioning", type=click.Choice(list(CONDITIONINGS)), default="image", show_default=True,
                     help="image: the AI conditioning that keeps the image path open, with focus, SPGD and "
                     "SPGD-clone references; paper-literal: the section 2.2 network as the earlier runs had it"),
        click.option("--train-factor", type=float, default=1.0, show_default=True,
                     help="beyond the paper: lengthen every training window by this factor (inference windows "
                     "unchanged)"),
        click.option("--probes", type=click.Choice(list(PROBES)), default="channels", show_default=True,
                     help="beyond the paper: zernike probes the AI on the channels (figures 10, 11) in the 14 "
                     "Zernike modes, its network 10Q / 6Q wide (<out>/<preset>-zernike-probes/...)"),
        click.option("--ai", "ai_items", multiple=True, metavar="KEY=VALUE",
                     help="beyond the paper: an AI setting (controller.ai.config.AIConfig; repeatable) for every "
                     "AI run, e.g. learning_rate=4e-4 (<out>/<preset>-ai-KEY=VALUE/...)"),
        click.option("--group", "groups", multiple=True, metavar="GROUP",
                     help="run only this group of runs (repeatable): a figure-11 point such as cn2_1.0e-15-w3.5, "
                     "or a transfer condition; the rest of the experiment resumes into the same folder later"),
    ]
    for option in reversed(options):  # click lists options in the order their decorators are written
        verb = option(verb)
    return verb


@click.command("experiment")
@click.argument("name", metavar="NAME")
@variant_options
@click.option("--device", default="cpu", show_default=True, help="cpu | cuda (plant FFTs and AI network)")
@click.option("--out", "out", type=click.Path(file_okay=False), default="experiment_results", show_default=True,
              help="results directory (<out>/<preset>/<experiment>/; <out>/<preset>-paper-literal/... for that "
              "conditioning)")
@click.option("--workers", type=int, default=None,
              help="runs in parallel, 1 core each: 1 runs them in this process, N > 1 on an embedded local Ray "
              "instance (loopback only); on a cluster the most runs in flight (default: all); with --estimate "
              "the runs per node [default: 2 for fig11, else 1]")
@click.option("--ray-address", default=None, metavar="HOST:PORT",
              help="run on this existing Ray cluster (default: $RAY_ADDRESS when set); the results directory must "
              "be shared storage the nodes write to")
@click.option("--estimate", "only_estimate", is_flag=True,
              help="time a few exchanges of each kind of run and print the estimated run time instead of running")
@click.option("--nodes", type=int, default=1, show_default=True,
              help="with --estimate: the sweep's wall time on this many nodes like this one")
@click.option("--progress/--no-progress", default=True, show_default=True, help="progress bars on stderr")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
def experiment_command(name: str, variant: Variant, device: str, out: str, workers: int | None,
                       ray_address: str | None, only_estimate: bool, nodes: int, progress: bool, as_json: bool) -> None:
    """Run the paper's experiment NAME (fig6, fig8, fig9, fig10, fig11, transfer or all) and write recordings,
    figures and summary.json under --out. Finished runs are kept: rerunning resumes where an interrupted run stopped."""
    try:
        if name not in NAMES:
            raise ExperimentError(f"unknown experiment {name!r}; choose one of {', '.join(NAMES)}")
        if variant.preset not in PRESETS:
            raise ExperimentError(f"unknown preset {variant.preset!r}; choose one of {', '.join(PRESETS)}")
        if nodes != 1 and not only_estimate:
            raise ExperimentError("--nodes goes with --estimate (a sweep runs on the nodes of its Ray cluster: "
                                  "--ray-address)")
        names = list(EXPERIMENTS) if name == "all" else [name]
        say = (lambda m: click.echo(m, err=True)) if progress else None
        for one in names:
            if only_estimate:
                from powerbeam.experiments.estimate import estimate, write_estimate
                from powerbeam.experiments.experiment import check_device

                check_device(device)
                result = estimate(one, variant, device, say=say, nodes=nodes, per_node=workers)
                write_estimate(variant.directory(Path(out), one), result)
                click.echo(json.dumps(result, indent=2) if as_json else
                           f"{one} ({variant.preset}): {result['runs']} runs, {result['exchanges']} exchanges, "
                           f"estimated {result['total_s']:.0f} s = {result['total_h']:.2f} h = "
                           f"{result['total_days']:.2f} days one run after another on this machine; "
                           f"{result['wall_s']:.0f} s = "
                           f"{result['wall_h']:.2f} h = {result['wall_days']:.2f} days on {nodes} node(s) x "
                           f"{result['runs_per_node']} runs at once")
                continue
            from powerbeam.experiments.experiment import run_experiment

            summary = run_experiment(one, variant, out=Path(out), device=device, workers=workers,
                                     ray_address=ray_address, progress=progress, say=say)
            click.echo(json.dumps(summary, indent=2) if as_json else format_numbers(summary))
    except _user_errors() as exc:
        raise click.ClickException(str(exc)) from None
