"""``powerbeam report``: the paper's kind of figures and a text summary from a recording.

Figures (PNG): metric J versus time with phase switches (paper figures 6, 8-10 a),
control trajectories of chosen channels (figures 6 b/d, 8-9 b/c), square-root
intensity snapshots of the PVA (figure 8 d-e), and loop latency histograms.
The summary lists duration, exchanges, mean metric per phase, message counts,
sequence gaps and drops. A truncated recording is reported as far as it reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.codec import FrameDecoder, decode_command, decode_rig_description
from protocol.errors import ProtocolError
from protocol.messages import FrameFlag
from recorder.reading import RecordingScan


@dataclass
class SequenceCheck:
    """Gaps and duplicates in one sender's sequence numbers."""

    seen: set[int] = field(default_factory=set)
    duplicates: int = 0

    def add(self, seq: int) -> None:
        if seq in self.seen:
            self.duplicates += 1
        self.seen.add(seq)

    def gaps(self) -> list[tuple[int, int]]:
        """Missing ranges (first, last) between the lowest and highest sequence number seen."""
        if not self.seen:
            return []
        s = np.array(sorted(self.seen))
        jumps = np.flatnonzero(np.diff(s) > 1)
        return [(int(s[i] + 1), int(s[i + 1] - 1)) for i in jumps]

    def summary(self) -> dict:
        gaps = self.gaps()
        return {"count": len(self.seen), "first": min(self.seen, default=0), "last": max(self.seen, default=0),
                "missing": sum(b - a + 1 for a, b in gaps), "gaps": gaps[:20], "duplicates": self.duplicates}


@dataclass
class RecordingAnalysis:
    """What a report needs, gathered in one streaming pass (images: a few snapshots only)."""

    description: object | None = None
    times: list[float] = field(default_factory=list)
    metrics: list[float] = field(default_factory=list)
    controls: list[np.ndarray] = field(default_factory=list)
    probe_count: int = 0
    frame_publish: dict[int, int] = field(default_factory=dict)
    frame_to_command_us: list[float] = field(default_factory=list)
    frames: SequenceCheck = field(default_factory=SequenceCheck)
    commands: SequenceCheck = field(default_factory=SequenceCheck)
    snapshots: dict[int, tuple[float, np.ndarray]] = field(default_factory=dict)
    phase_marks: list[tuple[float, str]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0
    first_log: int | None = None
    last_log: int | None = None


def analyse(scan: RecordingScan) -> RecordingAnalysis:
    """One streaming pass over ``scan``. Frames and commands are decoded with the rig's K and image
    shape (from its description), so a truncated command never counts as a valid shorter one; any seen
    before the description wait for it."""
    a = RecordingAnalysis()
    pending_commands = []
    early: list[tuple[str, bytes]] = []

    def shape() -> dict:
        d = a.description
        if d is None:
            return {}
        return {"channels": d.num_channels, "image_shape": d.image_shape}

    decode_frame = FrameDecoder()

    def take(leaf: str, data: bytes) -> None:
        try:
            if leaf == "frame":
                f = decode_frame(data, **shape())
                a.frames.add(f.seq)
                a.frame_publish[f.seq] = f.publish_time_ns
                if f.flags & FrameFlag.PROBE:
                    a.probe_count += 1
                else:
                    a.times.append(f.sim_time_s)
                    a.metrics.append(f.metric)
                    a.controls.append(f.control.copy())
                # Keep snapshots at powers of two and the latest; the report picks first/middle/last.
                if f.seq & (f.seq - 1) == 0:
                    a.snapshots[f.seq] = (f.sim_time_s, f.image.copy())
                a.snapshots[-1] = (f.sim_time_s, f.image)
            else:
                c = decode_command(data, channels=shape().get("channels"))
                a.commands.add(c.seq)
                pending_commands.append((c.frame_seq, c.publish_time_ns))
        except ProtocolError:
            a.undecodable += 1

    for msg in scan.messages():
        a.counts[msg.topic] = a.counts.get(msg.topic, 0) + 1
        a.first_log = msg.log_time if a.first_log is None else a.first_log
        a.last_log = msg.log_time
        leaf = msg.topic.rsplit("/", 1)[-1]
        try:
            if leaf == "info" and a.description is None:
                a.description = decode_rig_description(msg.data)
                for early_leaf, data in early:
                    take(early_leaf, data)
                early.clear()
            elif leaf in ("frame", "command"):
                if a.description is None:
                    early.append((leaf, msg.data))
                else:
                    take(leaf, msg.data)
            elif leaf == "phase":
                event = json.loads(msg.data)
                a.phase_marks.append((float(event.get("sim_time_s", 0.0)), str(event.get("phase", ""))))
        except (ProtocolError, ValueError):
            a.undecodable += 1
    for early_leaf, data in early:  # no description in the recording: decoded without K
        take(early_leaf, data)
    for frame_seq, t_cmd in pending_commands:
        t_frame = a.frame_publish.get(frame_seq)
        if t_frame:
            a.frame_to_command_us.append((t_cmd - t_frame) / 1e3)
    return a


def _phases(a: RecordingAnalysis) -> list[dict]:
    if not a.times:
        return []
    times = np.asarray(a.times)
    metrics = np.asarray(a.metrics)
    marks = sorted(a.phase_marks)
    if not marks:
        return [{"name": "run", "exchanges": int(times.size), "mean_metric": float(metrics.mean())}]
    bounds = [m[0] for m in marks] + [np.inf]
    out = []
    if times[0] < bounds[0]:
        sel = times < bounds[0]
        out.append({"name": "start", "exchanges": int(sel.sum()), "mean_metric": float(metrics[sel].mean())})
    for (t, name), t_next in zip(marks, bounds[1:], strict=False):
        sel = (times >= t) & (times < t_next)
        if sel.any():
            out.append({"name": name, "exchanges": int(sel.sum()), "mean_metric": float(metrics[sel].mean())})
    return out


def summarize(scan: RecordingScan, a: RecordingAnalysis) -> dict:
    recorder_summary = scan.metadata.get("recorder_summary", {})
    drops = json.loads(recorder_summary["dropped"]) if "dropped" in recorder_summary else None
    fc = np.asarray(a.frame_to_command_us)
    return {
        "file": str(scan.path),
        "complete": scan.complete,
        "stop_reason": scan.stop_reason,
        "duration_s": ((a.last_log - a.first_log) / 1e9) if a.first_log is not None else 0.0,
        "simulated_s": (a.times[-1] - a.times[0]) if len(a.times) > 1 else 0.0,
        "scenario": a.description.scenario if a.description else None,
        "exchanges": a.frames.summary()["count"],
        "probe_frames": a.probe_count,
        "mean_metric": float(np.mean(a.metrics)) if a.metrics else float("nan"),
        "phases": _phases(a),
        "messages": dict(sorted(a.counts.items())),
        "frames": a.frames.summary(),
        "commands": a.commands.summary(),
        "recorder_dropped": drops,
        "undecodable": a.undecodable,
        "frame_to_command_p50_us": float(np.percentile(fc, 50)) if fc.size else float("nan"),
        "frame_to_command_p99_us": float(np.percentile(fc, 99)) if fc.size else float("nan"),
    }


def write_figures(a: RecordingAnalysis, out_dir: Path, channels: list[int] | None = None) -> list[str]:
    """Write the PNG figures; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    times = np.asarray(a.times)
    if times.size:
        t_unit, scale = ("ms", 1e3) if times[-1] < 10 else ("s", 1.0)
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(times * scale, a.metrics, lw=0.8)
        for t, name in a.phase_marks:
            ax.axvline(t * scale, color="k", ls="--", lw=1)
            ax.text(t * scale, 1.02, name, fontsize=8)
        ax.set(xlabel=f"t, {t_unit}", ylabel="J", ylim=(0, 1.08), title="Performance metric")
        fig.tight_layout()
        written.append(_save(fig, out_dir / "metric.png"))

        controls = np.asarray(a.controls)
        names = [c.name for c in a.description.channels] if a.description else None
        chosen = channels if channels is not None else list(range(min(controls.shape[1], 6)))
        chosen = [c for c in chosen if 0 <= c < controls.shape[1]]
        if chosen:
            fig, ax = plt.subplots(figsize=(8, 3.5))
            for c in chosen:
                ax.plot(times * scale, controls[:, c], lw=0.8, label=names[c] if names else f"u{c}")
            ax.set(xlabel=f"t, {t_unit}", ylabel="control", title="Control trajectories")
            ax.legend(fontsize=7, ncol=3)
            fig.tight_layout()
            written.append(_save(fig, out_dir / "controls.png"))

    if a.snapshots:
        keys = sorted(k for k in a.snapshots if k > 0)
        picks = [keys[0]] if keys else []
        if len(keys) > 2:
            middle = max(keys) // 2 if not a.frames.seen else max(a.frames.seen) / 2
            picks.append(min(keys[1:], key=lambda k: abs(k - middle)))
        picks = [(f"frame {k}", a.snapshots[k]) for k in picks] + [("last frame", a.snapshots[-1])]
        fig, axes = plt.subplots(1, len(picks), figsize=(3.2 * len(picks), 3.2))
        for ax, (label, (t, img)) in zip(np.atleast_1d(axes), picks, strict=True):
            extent = None
            if a.description is not None:
                im = a.description.image
                x0, y0 = im.origin_x_m - im.pixel_pitch_m / 2, im.origin_y_m - im.pixel_pitch_m / 2
                extent = (x0, x0 + im.width * im.pixel_pitch_m, y0, y0 + im.height * im.pixel_pitch_m)
            ax.imshow(np.sqrt(np.maximum(img, 0)), origin="lower", cmap="inferno", extent=extent)
            ax.set_title(f"sqrt(I), {label}, t={t:.4g} s", fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "pva_snapshots.png"))

    fc = np.asarray(a.frame_to_command_us)
    pub = np.array([a.frame_publish[k] for k in sorted(a.frame_publish)], dtype=np.float64)
    period = np.diff(pub) / 1e3 if pub.size > 1 else np.array([])
    if fc.size or period.size:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        data = [(fc, "frame -> command (controller)"), (period, "frame period (loop)")]
        positive = [d[d > 0] for d, _ in data if d.size and (d > 0).any()]
        lo = min(x.min() for x in positive) if positive else 1.0
        hi = max(x.max() for x in positive) if positive else 10.0
        bins = np.logspace(np.log10(max(lo, 1e-1)), np.log10(max(hi, lo * 1.01)), 60)
        for d, label in data:
            if d.size:
                ax.hist(d[d > 0], bins=bins, histtype="step", label=label)
        ax.set(xscale="log", yscale="log", xlabel="us", ylabel="count", title="Loop latency")
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "latency.png"))
    return written


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def report(path: str | Path, out_dir: str | Path | None = None, channels: list[int] | None = None) -> dict:
    """Analyse a recording, write its figures, return the summary (with the figure paths)."""
    scan = RecordingScan(path)
    analysis = analyse(scan)
    summary = summarize(scan, analysis)
    target = Path(out_dir) if out_dir else Path(path).with_suffix("").with_name(Path(path).stem + "_report")
    summary["figures"] = write_figures(analysis, target, channels)
    return summary


def format_report(s: dict) -> str:
    lines = [f"{s['file']}: {'complete' if s['complete'] else 'TRUNCATED (' + str(s['stop_reason']) + ')'}",
             f"  scenario {s['scenario']}, {s['duration_s']:.2f} s wall, {s['simulated_s']:.4g} s simulated",
             f"  exchanges {s['exchanges']} frames ({s['probe_frames']} probes), mean J {s['mean_metric']:.4f}"]
    for p in s["phases"]:
        lines.append(f"  phase {p['name']}: {p['exchanges']} frames, mean J {p['mean_metric']:.4f}")
    for name in ("frames", "commands"):
        c = s[name]
        lines.append(f"  {name}: seq {c['first']}..{c['last']}, {c['count']} present, {c['missing']} missing, "
                     f"{c['duplicates']} duplicates" + (f", gaps {c['gaps']}" if c["gaps"] else ""))
    if s["recorder_dropped"] is not None:
        lines.append(f"  recorder dropped: {s['recorder_dropped']}")
    lines.append("  messages: " + ", ".join(f"{t} {n}" for t, n in s["messages"].items()))
    if s["figures"]:
        lines.append("  figures: " + ", ".join(s["figures"]))
    return "\n".join(lines)
