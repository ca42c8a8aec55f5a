"""PNG figures of the experiments in the paper's layout (figures 6, 8, 9, 10, 11 of section 3).

- figure 6: (a, c) J_t and (b, d) u_t of the soft and aggressive strategies, training then inference;
- figures 8, 9: (a) J_t of the AI and of no compensation, (b) the x/y slopes and (c) defocus
  coefficients, (figure 8 only) (d, e) sqrt-intensity on the PVA at the end without and with control;
- figure 10: (a) soft and (b) aggressive AI against SPGD and no compensation;
- figure 11: bars of the four strategies per wind speed, one panel per Cn2.

A vertical line marks where training (SPGD iterations) stops. Zernike coefficients are in Noll
order without piston (controller.zernike): q = 1, 2 the slopes, q = 3 defocus; the paper's list
calls defocus u_Z^4.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from powerbeam.experiments.analysis import Results, first, learner, zernike_coefficients
from powerbeam.experiments.runner import RunResult
from powerbeam.experiments.spec import Role
from powerbeam.experiments.trace import Trace

DPI = 110
COLORS = {"none": "0.55", "focus": "0.3", "spgd": "tab:blue", "ai": "tab:red", "ai_inference": "tab:orange",
          "clone": "tab:purple", "ai_spgd": "tab:green", "centroid": "tab:brown",
          "gradient": "tab:cyan"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)
    return path.name


def _references(ax, results: Results, scale: float) -> None:
    """The focus held, SPGD and the SPGD clone of the first seed, where the experiment has them."""
    for role, label in ((Role.FOCUS, "focus held"), (Role.SPGD, "SPGD"), (Role.CENTROID, "focus + centroid tilt"),
                        (Role.CLONE, "SPGD clone (inference)")):
        color = COLORS[role.key]
        run = first(results, role)
        if run is not None:
            _metric(ax, run.trace(), scale, label, color)


def _sensitivity(ax, runs: list[tuple[RunResult, str, str]], scale: float) -> None:
    """The diagnostics' tilt gain over time, as a fraction of the one-pixel tilt (controller.ai.diagnostics)."""
    import json

    for run, label, color in runs:
        path = run.directory / "diagnostics.json"
        if not path.is_file():
            continue
        series = json.loads(path.read_text())["series"]
        t = np.asarray(series["step"]) * run.summary["time_step_s"] * scale
        ratio = np.asarray([np.nan if v is None else v for v in series["tilt_gain_ratio"]], dtype=float)
        ax.plot(t, ratio, lw=0.8, color=color, label=label)
    ax.axhline(1.0, color="k", lw=0.6, ls=":")
    ax.axhline(0.0, color="k", lw=0.4)
    ax.set(ylabel="tilt gain / k R p (2L)", title="image sensitivity: tilt response per pixel of spot shift, "
           "relative to the one-pixel tilt (1 = corrects in one step)")
    ax.legend(fontsize=7, loc="upper left")


def _switch(ax, result: RunResult, scale: float) -> None:
    t = result.summary.get("switch_s")
    if t is not None:
        ax.axvline(t * scale, color="k", lw=1.2)


def _metric(ax, trace: Trace, scale: float, label: str, color: str) -> None:
    ax.plot(trace.time_s * scale, trace.metric, lw=0.5, color=color, label=label)


def fig6(results: Results, out: Path) -> list[str]:
    """Figure 6 for the tuned network (and the same layout for the literal network of section 2.2)."""
    plt = _pyplot()
    written = []
    none = first(results, Role.OPEN).trace()
    for network in ("tuned", "literal"):
        fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
        for row, strategy in enumerate(("soft", "aggressive")):
            run = first(results, Role.LEARNER, f"{strategy}-{network}")
            trace = run.trace()
            minutes = 1 / 60
            ax = axes[row, 0]
            _metric(ax, none, minutes, "no control", COLORS["none"])
            _metric(ax, trace, minutes, f"AI {strategy}", COLORS["ai"])
            _switch(ax, run, minutes)
            ax.set(ylabel="J", ylim=(0, 1.05), title=f"({'ac'[row]}) J_t, {strategy} strategy (seed {run.spec.seed})")
            ax.legend(fontsize=7, loc="lower right")
            ax = axes[row, 1]
            for k, name in enumerate(c.name for c in trace.description.channels):
                ax.plot(trace.time_s * minutes, trace.control[:, k], lw=0.7, label=name)
            _switch(ax, run, minutes)
            ax.set(ylabel="u", title=f"({'bd'[row]}) u_t, {strategy} strategy")
            ax.legend(fontsize=7, loc="lower right")
        for ax in axes[1]:
            ax.set_xlabel("t, min")
        fig.suptitle(f"Tracking task (section 3.1), {network} network: training, then inference (vertical line)",
                     fontsize=10)
        fig.tight_layout()
        written.append(_save(fig, out / ("fig6.png" if network == "tuned" else "fig6_literal.png")))
    return written


def _pva(ax, trace: Trace, title: str) -> None:
    im = trace.description.image
    x0, y0 = im.origin_x_m - im.pixel_pitch_m / 2, im.origin_y_m - im.pixel_pitch_m / 2
    extent = (x0, x0 + im.width * im.pixel_pitch_m, y0, y0 + im.height * im.pixel_pitch_m)
    ax.imshow(np.sqrt(np.maximum(trace.image, 0)), origin="lower", cmap="inferno", extent=extent)
    ax.set(title=title, xlabel="x, m", ylabel="y, m")


def _zernike(results: Results, out: Path, name: str, images: bool) -> list[str]:
    plt = _pyplot()
    ai, none = first(results, Role.LEARNER), first(results, Role.OPEN)
    ai_trace, none_trace = ai.trace(), none.trace()
    coefficients, names = zernike_coefficients(ai_trace)
    msec = 1e3
    fig = plt.figure(figsize=(11, 11.5 if images else 9))
    grid = fig.add_gridspec(4 if images else 3, 2, height_ratios=[1, 1, 0.8, 1.3] if images else [1, 1, 0.8])
    ax = fig.add_subplot(grid[0, :])
    _metric(ax, none_trace, msec, "no compensation", COLORS["none"])
    _references(ax, results, msec)
    _metric(ax, ai_trace, msec, "AI controller", COLORS["ai"])
    _switch(ax, ai, msec)
    ax.set(xlabel="t, ms", ylabel="J", ylim=(0, 1.05), title="(a) performance metric J_t")
    ax.legend(fontsize=8, loc="upper right")
    ax = fig.add_subplot(grid[1, 0])
    for q in (0, 1):
        ax.plot(ai_trace.time_s * msec, coefficients[:, q], lw=0.6, label=f"u_Z^{q + 1} ({names[q]})")
    _switch(ax, ai, msec)
    ax.set(xlabel="t, ms", ylabel="rad RMS", title="(b) x- and y-slopes")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[1, 1])
    ax.plot(ai_trace.time_s * msec, coefficients[:, 2], lw=0.6, color="tab:green", label=f"u_Z^3 ({names[2]})")
    _switch(ax, ai, msec)
    ax.set(xlabel="t, ms", ylabel="rad RMS", title="(c) defocus (Noll q = 3; the paper's u_Z^4)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[2, :])
    refs = [(ai, "AI controller", COLORS["ai"])]
    clone = first(results, Role.CLONE)
    if clone is not None:
        refs.append((clone, "SPGD clone", COLORS["clone"]))
    _sensitivity(ax, refs, msec)
    _switch(ax, ai, msec)
    ax.set_xlabel("t, ms")
    if images:
        t_end = ai_trace.time_s[-1] * msec
        _pva(fig.add_subplot(grid[3, 0]), none_trace, f"(d) sqrt(I), no compensation, t = {t_end:.0f} ms")
        _pva(fig.add_subplot(grid[3, 1]), ai_trace, f"(e) sqrt(I), AI controller, t = {t_end:.0f} ms")
    fig.tight_layout()
    return [_save(fig, out / f"{name}.png")]


def fig8(results: Results, out: Path) -> list[str]:
    return _zernike(results, out, "fig8", images=True)


def fig9(results: Results, out: Path) -> list[str]:
    return _zernike(results, out, "fig9", images=False)


def fig10(results: Results, out: Path) -> list[str]:
    plt = _pyplot()
    none, spgd = first(results, Role.OPEN).trace(), first(results, Role.SPGD)
    msec = 1e3
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True, gridspec_kw={"height_ratios": [1, 1, 0.8]})
    for ax, strategy, panel in zip(axes[:2], ("soft", "aggressive"), "ab", strict=True):
        ai = learner(results, strategy)
        _metric(ax, none, msec, "no compensation", COLORS["none"])
        _references(ax, results, msec)
        rate = ai.summary["controller_status"].get("learning_rate")
        _metric(ax, ai.trace(), msec, f"AI {strategy}" + (f" (lr {rate:g})" if rate else ""), COLORS["ai"])
        _switch(ax, spgd, msec)
        ax.set(ylabel="J", ylim=(0, 1.05), title=f"({panel}) {strategy} training strategy; SPGD off / AI inference "
               "after the line")
        ax.legend(fontsize=8, loc="upper right")
    refs = [(learner(results, "soft"), "AI soft", COLORS["ai"]),
            (learner(results, "aggressive"), "AI aggressive", COLORS["ai_inference"])]
    clone = first(results, Role.CLONE)
    if clone is not None:
        refs.append((clone, "SPGD clone", COLORS["clone"]))
    _sensitivity(axes[2], refs, msec)
    _switch(axes[2], spgd, msec)
    axes[2].set_xlabel("t, ms")
    fig.tight_layout()
    return [_save(fig, out / "fig10.png")]


def fig11(results: Results, out: Path, numbers: dict) -> list[str]:
    plt = _pyplot()
    points = numbers["points"]
    cn2s = sorted({p["cn2"] for p in points})
    fig, axes = plt.subplots(1, len(cn2s), figsize=(4.2 * len(cn2s), 4), sharey=True, squeeze=False)
    series = [("none", "no compensation", COLORS["none"]), ("focus", "focus held", COLORS["focus"]),
              ("spgd", "SPGD", COLORS["spgd"]), ("ai_train", "AI training", COLORS["ai"]),
              ("ai_inference", "AI inference", COLORS["ai_inference"]),
              ("ai_spgd_inference", "AI + SPGD inference", COLORS["ai_spgd"]),
              ("clone_inference", "SPGD clone", COLORS["clone"]),
              ("centroid", "focus + centroid tilt", COLORS["centroid"]),
              ("gradient_inference", "probe regression inference", COLORS["gradient"])]
    series = [s for s in series if any(s[0] in p for p in points)]
    # Each seed's value as a dot on its bar (the bar is the mean over seeds).
    seeds = [v["points"] for v in (numbers.get("per_seed") or {}).values()]
    for ax, cn2 in zip(axes[0], cn2s, strict=True):
        chosen = sorted((p for p in points if p["cn2"] == cn2), key=lambda p: p["wind_m_s"])
        x = np.arange(len(chosen))
        width = 0.8 / len(series)
        for i, (key, label, color) in enumerate(series):
            at = x + (i - (len(series) - 1) / 2) * width
            ax.bar(at, [p.get(key) or 0.0 for p in chosen], width, label=label, color=color)
            for seed_points in seeds:
                by_group = {p["group"]: p for p in seed_points}
                values = [by_group.get(p["group"], {}).get(key) for p in chosen]
                ax.plot(at, [np.nan if v is None else v for v in values], "k.", markersize=3)
        ax.set_xticks(x, [f"{p['wind_m_s']:g}" for p in chosen])
        ax.set(xlabel="wind, m/s", title=f"Cn2 = {cn2:.1e} m^-2/3")
    axes[0, 0].set_ylabel("<J>")
    axes[0, 0].set_ylim(0, 1.0)
    # One legend above the panels: inside, it would hide the first bars.
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(series), 4), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.86))
    return [_save(fig, out / "fig11.png")]


def transfer(results: Results, out: Path, numbers: dict) -> list[str]:
    """Mean J per test condition: no compensation, SPGD, the centroid law and each learner's pure inference."""
    from powerbeam.experiments.definitions import TRANSFER_LEARNERS, TRANSFER_TESTS

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    series = [("none", "no compensation", COLORS["none"]), ("spgd", "SPGD (iterating)", COLORS["spgd"]),
              ("centroid", "focus + centroid tilt", COLORS["centroid"]),
              *[(key, f"{key} (pure inference)", COLORS["gradient" if key == "gradient" else "ai_inference"])
                for key in TRANSFER_LEARNERS]]
    tests = list(TRANSFER_TESTS)
    x = np.arange(len(tests))
    width = 0.8 / len(series)
    for i, (kind, label, color) in enumerate(series):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, [numbers.get(f"{kind}_{t}") or 0.0 for t in tests], width,
               label=label, color=color)
    ax.set_xticks(x, tests)
    ax.set(ylabel="<J>", ylim=(0, 1), title="Trained on one realization, inference on others (cold start)")
    ax.legend(fontsize=8, ncol=3, frameon=False)
    fig.tight_layout()
    return [_save(fig, out / "transfer.png")]


FIGURES: dict[str, Callable[..., list[str]]] = {"fig6": fig6, "fig8": fig8, "fig9": fig9, "fig10": fig10,
                                               "fig11": fig11, "transfer": transfer}
"""Figure writers by experiment; fig11 and transfer also take the experiment's numbers."""
NEEDS_NUMBERS = ("fig11", "transfer")
