"""``powerbeam record``: everything under powerbeam/<rig>/** to MCAP (the shell around RecorderService)."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, config_option, node_option, service_model, summary_options, transport_options
from recorder.service import RecorderService, RecorderServiceConfig
from recorder.writer import COMPRESSIONS, Compression, WriterConfig


@click.command("record")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--out", "-o", "path", default="run.mcap", show_default=True,
              help="MCAP file to write (an existing file is never overwritten: run.1.mcap, ...)")
@click.option("--compression", type=click.Choice(sorted(COMPRESSIONS)), default="none", show_default=True,
              help="chunk compression: none keeps up with the fastest loop; zstd halves tracking files "
                   "(PVA speckle barely compresses) at ~1000 frames/s")
@click.option("--chunk-interval", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="close a chunk at least this often, seconds (crash-safety horizon)")
@click.option("--preview-hz", type=click.FloatRange(min=0), default=10.0, show_default=True,
              help="rate of foxglove.RawImage previews of the PVA frames (0 = none)")
@click.option("--rotate-s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="start a new file after this many seconds")
@click.option("--rotate-mb", type=click.FloatRange(min=0, min_open=True), default=None,
              help="start a new file after this many MB")
@node_option("recorder")
@click.option("--expect", multiple=True, metavar="NODE",
              help="announce only once this node has registered the recording subscription (repeatable)")
@summary_options("the recording summary")
@config_option("recorder (recorder.service.RecorderServiceConfig)")
@click.pass_context
def record_command(ctx: click.Context, link: Link, config_path: str | None, as_json: bool, quiet: bool,
                   **flags) -> None:
    """Record everything under powerbeam/<rig>/** to MCAP until stopped (Ctrl-C)."""
    if config_path:
        config = service_model(ctx, RecorderServiceConfig, config_path)
    else:
        rotate_mb = flags["rotate_mb"]
        writer = WriterConfig(compression=Compression(flags["compression"]), chunk_interval_s=flags["chunk_interval"],
                              preview_hz=flags["preview_hz"], rotate_s=flags["rotate_s"],
                              rotate_bytes=int(rotate_mb * 1e6) if rotate_mb else None)
        config = RecorderServiceConfig(
            rig=link.rig, node=flags["node"], path=flags["path"], writer=writer, expect=tuple(flags["expect"]),
            summary_path=flags["summary_path"], transport=link.transport)
    summary = RecorderService(config).serve(link.parent_pid)
    if not quiet:
        click.echo(json.dumps(summary, indent=2) if as_json else format_recording(summary))


def format_recording(s: dict) -> str:
    lines = [f"recorded {s['messages']} messages ({s['bytes'] / 1e6:.1f} MB) to {', '.join(s['files'])}"]
    for topic, c in sorted(s["channels"].items()):
        drop = f", {c['dropped']} DROPPED" if c["dropped"] else ""
        lines.append(f"  {topic:40s} {c['messages']:>9d}{drop}")
    if s["dropped"]:
        lines.append(f"  WARNING: {s['dropped']} messages dropped")
    for e in s.get("errors", []):
        lines.append(f"  error: {e}")
    return "\n".join(lines)
