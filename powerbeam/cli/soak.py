"""``powerbeam soak``: a long run at full rate with the recorder, then the audit (docs/reliability.md)."""

from __future__ import annotations

import json

import click


@click.command("soak")
@click.option("--duration", type=click.FloatRange(min=1), default=600.0, show_default=True, help="seconds")
@click.option("--out", "-o", default="soak.mcap", show_default=True, help="recording (rotated every GB)")
@click.option("--grid", type=click.IntRange(min=8), default=64, show_default=True,
              help="tracking grid (pixels per side): 64 keeps a 10-minute recording near 10 GB")
@click.option("--compression", type=click.Choice(["zstd", "lz4", "none"]), default="zstd", show_default=True)
@click.option("--warmup", type=click.FloatRange(min=0), default=None,
              help="seconds before memory is first measured [default: a quarter of the run, 5 s to half of it]")
@click.option("--keep", is_flag=True, help="keep the recording after the audit")
@click.option("--json", "as_json", is_flag=True)
def soak_command(duration: float, out: str, grid: int, compression: str, warmup: float | None, keep: bool,
                 as_json: bool) -> None:
    """Long run at full rate with the recorder; then audit sequence numbers and memory growth."""
    from powerbeam.soak import format_soak, soak

    if warmup is not None and warmup >= duration:
        raise click.UsageError(f"--warmup {warmup:g} s leaves nothing of a {duration:g} s soak to measure")
    r = soak(duration, out=out, grid=grid, compression=compression, warmup_s=warmup, keep=keep,
             progress=lambda m: click.echo(f"[soak] {m}", err=True))
    click.echo(json.dumps(r, indent=2) if as_json else format_soak(r))
    if not r["passed"]:
        raise SystemExit(1)
