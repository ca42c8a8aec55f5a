"""``powerbeam replay``: a recording republished with its timing, or a controller re-evaluated on it."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, transport_options


@click.command("replay")
@transport_options(default_listen=("tcp/127.0.0.1:7448",))
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--speed", default="1", show_default=True, help="time scale (2 = twice as fast) or 'max'")
@click.option("--loop", is_flag=True, help="replay again and again until Ctrl-C")
@click.option("--topic", "topics", multiple=True, metavar="GLOB", help="only topics matching (repeatable)")
@click.option("--rename-rig", default=None, help="publish under powerbeam/<NAME>/... instead")
@click.option("--wait-for", multiple=True, metavar="NODE",
              help="start only when this node of the target rig is alive (repeatable)")
@click.option("--controller", "controller", default=None,
              help="instead of publishing: re-run this controller open loop on the recorded frames")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="controller seed (default: the run's)")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="controller setting (repeatable)")
@click.option("--fail-above", type=float, default=None,
              help="with --controller: exit 1 if any command differs by more than this")
@click.option("--json", "as_json", is_flag=True)
def replay_command(link: Link, file: str, controller: str | None, as_json: bool, **flags) -> None:
    """Republish a recording onto Zenoh with its timing, or re-evaluate a controller on it (--controller)."""
    if controller:
        _reevaluate(file, controller, as_json, flags["seed"], flags["settings"], flags["fail_above"])
    else:
        _republish(file, link, as_json, flags["speed"], flags["loop"], flags["topics"], flags["rename_rig"],
                   flags["wait_for"])


def _reevaluate(file: str, controller: str, as_json: bool, seed: int | None, settings: tuple[str, ...],
                fail_above: float | None) -> None:
    from plant.scenarios import parse_overrides
    from powerbeam.reevaluate import reevaluate

    r = reevaluate(file, controller, seed=seed, overrides=parse_overrides(settings))
    if as_json:
        click.echo(json.dumps(r, indent=2))
    else:
        verdict = "reproduced exactly" if r["exact"] else f"max |diff| {r['max_abs_diff_all']:.3g}"
        click.echo(f"{controller} (seed {r['seed']}) on {file}: {r['commands_compared']} of "
                   f"{r['commands_recorded']} recorded commands compared, {verdict}, "
                   f"{r['kind_mismatches']} kind mismatches")
        worst = sorted(zip(r["max_abs_diff"], r["channels"], strict=True), reverse=True)[:5]
        if not r["exact"]:
            click.echo("  largest per channel: " + ", ".join(f"{n} {d:.3g}" for d, n in worst))
    if fail_above is not None and r["max_abs_diff_all"] > fail_above:
        raise SystemExit(1)


def _republish(file: str, link: Link, as_json: bool, speed: str, loop: bool, topics: tuple[str, ...],
               rename_rig: str | None, wait_for: tuple[str, ...]) -> None:
    from recorder.reading import RecordingError
    from recorder.replay import republish

    try:
        scale = None if speed == "max" else float(speed)
    except ValueError:
        raise click.BadParameter(f"{speed!r} is not a number or 'max'", param_hint="--speed") from None
    if scale is not None and scale <= 0:
        raise RecordingError(f"speed must be > 0 (or max), got {speed}")
    stop = {"now": False}

    import signal

    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("now", True))
    try:
        r = republish(file, link.transport, speed=scale, loop=loop,
                      topics=list(topics) or None, rig=rename_rig, stop=lambda: stop["now"],
                      wait_for=tuple(wait_for))
    except KeyboardInterrupt:
        click.echo("replay: interrupted", err=True)
        raise SystemExit(130) from None
    if as_json:
        click.echo(json.dumps(r, indent=2))
    else:
        total = sum(r["published"].values())
        click.echo(f"replayed {total} messages from {file} ({r['passes']} pass(es))")
        for topic, n in sorted(r["published"].items()):
            click.echo(f"  {topic:40s} {n:>9d}")
