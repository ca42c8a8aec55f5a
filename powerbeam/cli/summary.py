"""The human summary of a run (``powerbeam run`` and ``powerbeam controller``)."""

from __future__ import annotations

import math


def _fmt(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def format_summary(s: dict) -> str:
    """The human run summary."""
    lines = [
        f"powerbeam run: scenario {s.get('scenario')} ({s.get('mode')}), controller {s.get('controller')}, "
        f"seed {s.get('seed')}",
        f"  exchanges    {s['exchanges']} ({s.get('updates', 0)} updates) in {s.get('wall_s', 0):.2f} s "
        f"= {s.get('exchanges_per_s', 0):.0f} /s",
        f"  metric J     mean {_fmt(s['mean_metric'])}, final {_fmt(s['final_metric'])}, "
        f"second half {_fmt(s.get('mean_metric_second_half'))}",
    ]
    for p in s.get("phases", []):
        lines.append(f"  phase        {p['name']}: {p['exchanges']} exchanges, mean J {_fmt(p['mean_metric'])}")
    lines.append(
        f"  loop RTT     p50 {_fmt(s.get('rtt_p50_us'), 0)} us, p99 {_fmt(s.get('rtt_p99_us'), 0)} us, "
        f"max {_fmt(s.get('rtt_max_us'), 0)} us, jitter {_fmt(s.get('jitter_us'), 0)} us"
    )
    lines.append(
        f"  compute      p50 {_fmt(s.get('compute_p50_us'), 0)} us, p99 {_fmt(s.get('compute_p99_us'), 0)} us; "
        f"overruns {s.get('overruns', 0)} (budget {_fmt(s.get('budget_us'), 0)} us)"
    )
    diag = s.get("diagnostics") or {}
    for phase in ("train", "inference"):
        d = diag.get(phase)
        if d:
            unit = "rad RMS/px" if s.get("scenario") == "beam" else "units/px"
            lines.append(
                f"  AI {phase:9}  image sensitivity {_fmt(d['image_sensitivity'], 4)} {unit} (tilt gain "
                f"{_fmt(d['tilt_gain_ratio'], 2)} x {_fmt(diag.get('reference_tilt_gain'), 3)}), image share "
                f"{_fmt(d['image_share'], 2)}, dead features {_fmt(d['dead_features'], 1)} of {d['features']}"
                + (f", bias share {_fmt(d['bias_share'], 2)}" if "bias_share" in d else ""))
    extra = {k: s[k] for k in ("stale_frames", "safe_frames", "protocol_errors", "resends") if s.get(k)}
    if extra:
        lines.append("  anomalies    " + ", ".join(f"{k} {v}" for k, v in extra.items()))
    rec = s.get("recording")
    if rec:
        counts = ", ".join(f"{t.rsplit('/', 1)[-1] if '/status/' not in t else t.split('/', 2)[-1]} {c['messages']}"
                           for t, c in sorted(rec["channels"].items()))
        lines.append(f"  recording    {', '.join(rec['files'])}: {rec['messages']} messages ({counts})")
        if rec["dropped"]:
            lines.append(f"  WARNING      recorder dropped {rec['dropped']} messages: " + ", ".join(
                f"{t} {c['dropped']}" for t, c in rec["channels"].items() if c["dropped"]))
    view = s.get("view")
    if view:
        lines.append(f"  WARNING      live view failed ({view['failed']}); the loop went on without it"
                     if "failed" in view else f"  live view    {view['url']}: {view.get('frames', 0)} frames taken, "
                          f"{view.get('images', 0)} images sent, {view['cpu_s']:.2f} s CPU")
    return "\n".join(lines)
