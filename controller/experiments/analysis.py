"""The numbers of each experiment (what docs/results.md compares with the paper), from its runs' traces.

Every number is a mean of J over frames measured under APPLY (the control state; probes
excluded) in a window of simulated time: the training and inference phases of the AI run
(or SPGD's iterate / hold phases), and the same windows of the no-compensation run with
the same seed, i.e. the same turbulence (section 3.2, figures 8-11).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.experiments.runner import RunResult
from controller.experiments.trace import Trace

Results = dict[str, RunResult]


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values, dtype=np.float64)) if values.size else None


def phase_mean(trace: Trace, phase: str) -> float | None:
    """Mean J of the frames measured in ``phase``."""
    return _mean(trace.metric[trace.phase_mask(phase)])


def phase_span(trace: Trace, phase: str, step_s: float) -> tuple[float, float] | None:
    """[start, end) simulated seconds of ``phase``."""
    mask = trace.phase_mask(phase)
    if not mask.any():
        return None
    t = trace.time_s[mask]
    return float(t[0]), float(t[-1] + step_s)


def window_mean(trace: Trace, span: tuple[float, float] | None) -> float | None:
    """Mean J of the frames in a [start, end) window (None for no window)."""
    if span is None:
        return None
    return _mean(trace.metric[trace.window(*span)])


def zernike_coefficients(trace: Trace, n_z: int = 4) -> tuple[np.ndarray, tuple[str, ...]]:
    """u_Z (n, Q) of every APPLY frame, least-squares from the rig commands (u = u_Z R, section 2.6), and mode names.

    Exact for the AI's commands in Zernike space (they lie in the row space of R); for any other
    command it is the projection onto the Q lowest modes.
    """
    from controller.zernike import ZernikeBasis

    basis = ZernikeBasis.from_description(trace.description, n_z)
    return trace.control.astype(np.float64) @ np.linalg.pinv(basis.matrix), basis.names


def _by_prefix(results: Results, prefix: str) -> list[RunResult]:
    return [r for name, r in results.items() if name.startswith(prefix)]


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b - 1.0


def _range(values: list[float | None]) -> dict | None:
    v = [x for x in values if x is not None]
    if not v:
        return None
    return {"min": min(v), "max": max(v), "mean": float(np.mean(v)), "count": len(v)}


def fig6(results: Results) -> dict:
    """Per run: J in training and in inference; per strategy and network: the range over seeds."""
    runs = {}
    groups: dict[str, dict[str, list]] = {}
    none = _by_prefix(results, "none")
    step = none[0].summary["time_step_s"] if none else 0.1
    for name, r in results.items():
        trace = r.trace()
        if r.spec.controller == "none":
            runs[name] = {"mean": _mean(trace.metric)}
            continue
        entry = {"train": phase_mean(trace, "train"), "inference": phase_mean(trace, "inference"),
                 "switch_s": r.summary["switch_s"], "seed": r.spec.seed}
        if none:
            entry["none_inference"] = window_mean(none[0].trace(), phase_span(trace, "inference", step))
        runs[name] = entry
        g = groups.setdefault(r.spec.group, {"train": [], "inference": []})
        g["train"].append(entry["train"])
        g["inference"].append(entry["inference"])
    return {"runs": runs, "groups": {k: {p: _range(v) for p, v in g.items()} for k, g in groups.items()}}


def _zernike_pair(results: Results) -> dict:
    """Figures 8, 9: AI (Zernike) vs no compensation in the AI's training and inference windows."""
    ai = _by_prefix(results, "ai")[0]
    none = _by_prefix(results, "none")[0]
    step = ai.summary["time_step_s"]
    ai_trace, none_trace = ai.trace(), none.trace()
    train, inference = phase_span(ai_trace, "train", step), phase_span(ai_trace, "inference", step)
    coefficients, names = zernike_coefficients(ai_trace)
    end_train = int(np.flatnonzero(ai_trace.phase_mask("train"))[-1]) if ai_trace.phase_mask("train").any() else -1
    return {
        "ai_train": phase_mean(ai_trace, "train"),
        "ai_inference": phase_mean(ai_trace, "inference"),
        "none_train": window_mean(none_trace, train),
        "none_inference": window_mean(none_trace, inference),
        "none_all": _mean(none_trace.metric),
        "ai_final": float(ai_trace.metric[-1]),
        "none_final": float(none_trace.metric[-1]),
        "switch_s": ai.summary["switch_s"],
        "train_window_s": train,
        "inference_window_s": inference,
        "zernike_end_of_training": dict(zip(names[:3], coefficients[end_train, :3].tolist(), strict=True)),
        "zernike_final": dict(zip(names[:3], coefficients[-1, :3].tolist(), strict=True)),
        "ai_parameters": ai.summary["controller_status"].get("parameters"),
    }


def fig10(results: Results) -> dict:
    """SPGD (iterate, hold), AI soft and aggressive (train, inference), and no compensation in the same windows."""
    spgd = _by_prefix(results, "spgd")[0]
    none = _by_prefix(results, "none")[0]
    step = spgd.summary["time_step_s"]
    spgd_trace, none_trace = spgd.trace(), none.trace()
    on, off = phase_span(spgd_trace, "iterate", step), phase_span(spgd_trace, "hold", step)
    out = {
        "spgd_on": phase_mean(spgd_trace, "iterate"), "spgd_off": phase_mean(spgd_trace, "hold"),
        "none_on": window_mean(none_trace, on), "none_off": window_mean(none_trace, off),
        "switch_s": spgd.summary["switch_s"],
    }
    for strategy in ("soft", "aggressive"):
        ai = _by_prefix(results, f"ai-{strategy}")[0]
        trace = ai.trace()
        out[f"ai_{strategy}_train"] = phase_mean(trace, "train")
        out[f"ai_{strategy}_inference"] = phase_mean(trace, "inference")
        out[f"ai_{strategy}_final"] = float(trace.metric[-1])
        out[f"ai_{strategy}_learning_rate"] = ai.summary["controller_settings"].get("learning_rate")
    out["ai_soft_train_vs_spgd"] = _ratio(out["ai_soft_train"], out["spgd_on"])
    out["ai_aggressive_train_vs_spgd"] = _ratio(out["ai_aggressive_train"], out["spgd_on"])
    return out


def fig11(results: Results) -> dict:
    """Per (Cn2, wind): no compensation, SPGD, AI training, AI inference means; AI relative to SPGD."""
    points = []
    windows = {}

    def condition(group: str) -> tuple[float, float]:
        plant = results[f"none-{group}"].spec.plant
        return plant["cn2"], plant["wind_speed_m_s"]

    for group in sorted({r.spec.group for r in results.values()}, key=condition):
        none, spgd, ai = (results[f"{c}-{group}"] for c in ("none", "spgd", "ai"))
        step = ai.summary["time_step_s"]
        ai_trace, none_trace = ai.trace(), none.trace()
        train, inference = phase_span(ai_trace, "train", step), phase_span(ai_trace, "inference", step)
        p = {
            "group": group, "cn2": none.spec.plant["cn2"], "wind_m_s": none.spec.plant["wind_speed_m_s"],
            "none": window_mean(none_trace, train), "none_inference_window": window_mean(none_trace, inference),
            "spgd": _mean(spgd.trace().metric),
            "ai_train": phase_mean(ai_trace, "train"), "ai_inference": phase_mean(ai_trace, "inference"),
        }
        p["ai_train_vs_spgd"] = _ratio(p["ai_train"], p["spgd"])
        p["ai_inference_vs_spgd"] = _ratio(p["ai_inference"], p["spgd"])
        points.append(p)
        windows = {"train_window_s": train, "inference_window_s": inference}
    return {
        "points": points,
        "ai_train_vs_spgd": _range([p["ai_train_vs_spgd"] for p in points]),
        "ai_inference_vs_spgd": _range([p["ai_inference_vs_spgd"] for p in points]),
        **windows,
    }


ANALYSES: dict[str, Callable[[Results], dict]] = {
    "fig6": fig6, "fig8": _zernike_pair, "fig9": _zernike_pair, "fig10": fig10, "fig11": fig11,
}
