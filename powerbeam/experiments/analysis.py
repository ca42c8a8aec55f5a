"""The numbers of each experiment (what docs/results.md compares with the paper), from its runs' traces.

Every number is a mean of J over frames measured under APPLY (the control state; probes
excluded) in a window of simulated time: the training and inference phases of the AI run
(or SPGD's iterate / hold phases), and the same windows of the no-compensation run with
the same seed, i.e. the same turbulence (section 3.2, figures 8-11).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from powerbeam.experiments.runner import RunResult
from powerbeam.experiments.spec import Role
from powerbeam.experiments.trace import Trace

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


def with_role(results: Results, role: Role, group: str | None = None) -> list[RunResult]:
    """The runs of ``role`` (in ``group`` if given), in the experiment's run order."""
    return [r for r in results.values() if r.spec.role is role and (group is None or r.spec.group == group)]


def first(results: Results, role: Role, group: str | None = None) -> RunResult | None:
    """The first run of ``role`` (in ``group``), None if the experiment has none."""
    found = with_role(results, role, group)
    return found[0] if found else None


def in_group(results: Results, group: str) -> list[RunResult]:
    """The runs of ``group``, whatever their roles, in the experiment's run order."""
    return [r for r in results.values() if r.spec.group == group]


def learner(results: Results, strategy: str) -> RunResult:
    """The first learner trained with ``strategy`` (the AI's own setting: figure 10's soft and aggressive)."""
    return next(r for r in with_role(results, Role.LEARNER) if r.spec.settings.get("strategy") == strategy)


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
    none = with_role(results, Role.OPEN)
    step = none[0].summary["time_step_s"] if none else 0.1
    for name, r in results.items():
        trace = r.trace()
        if r.spec.role is Role.OPEN:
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


DIAGNOSTIC_KEYS = ("image_sensitivity", "tilt_gain_ratio", "image_share", "dead_features")


def _diagnostics(run: RunResult, key: str) -> dict:
    """The AI run's diagnostics (controller.ai.diagnostics) as flat numbers ``<key>_<quantity>_<phase>``."""
    d = run.summary.get("diagnostics") or {}
    out: dict = {}
    for phase in ("train", "inference"):
        entry = d.get(phase) or {}
        for q in DIAGNOSTIC_KEYS:
            if entry.get(q) is not None:
                out[f"{key}_{q}_{phase}"] = entry[q]
    train = d.get("train") or {}
    for q in ("bias_share", "probe_rule_ratio", "probe_lowered_fraction"):
        if train.get(q) is not None:
            out[f"{key}_{q}"] = train[q]
    if d.get("reference_tilt_gain") is not None:
        out["reference_tilt_gain"] = d["reference_tilt_gain"]
    return out


def inference_detail(run: RunResult, key: str) -> dict:
    """A learning run's pure inference in detail: J (the PVA's power in the bucket, eq. (J)) by quarters of the
    window and its lowest value, the RMS jitter of the spot's centroid on the PVA image, and the loop-gain
    bound's largest tilt-gain ratio raw and applied (controller.ai.loopgain) where it had one."""
    trace = run.trace()
    mask = trace.phase_mask("inference")
    out: dict = {}
    if mask.any():
        j = trace.metric[mask].astype(np.float64)
        for i, quarter in enumerate(np.array_split(j, 4)):
            out[f"{key}_inference_q{i + 1}"] = _mean(quarter)
        out[f"{key}_inference_lowest"] = float(j.min())
        if trace.centroid is not None:
            centroid = trace.centroid[mask].astype(np.float64)
            finite = np.isfinite(centroid).all(axis=1)
            if finite.sum() > 1:
                # RMS distance of the spot's centroid from its mean (pixels): the jitter the law leaves.
                c = centroid[finite]
                out[f"{key}_inference_centroid_jitter_px"] = float(np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1))))
    loop = (run.summary.get("diagnostics") or {}).get("loop_gain")
    if loop:
        out[f"{key}_loop_gain_max_ratio"] = loop["loop_gain_max_ratio"]
        out[f"{key}_loop_gain_max_applied"] = loop["loop_gain_max_applied"]
    return out


def _gradient(results: Results, key: str = "gradient") -> dict:
    """The probe-regression learner's run: J in its training and inference, its details."""
    found = first(results, Role.GRADIENT)
    if found is None:
        return {}
    trace = found.trace()
    return {f"{key}_train": phase_mean(trace, "train"), f"{key}_inference": phase_mean(trace, "inference"),
            **inference_detail(found, key), **_diagnostics(found, key)}


def _windows(results: Results, role: Role, windows: dict[str, tuple[float, float] | None]) -> dict:
    """Mean J of the run of ``role`` in each named window, keyed ``<role key>_<window>`` (empty without one)."""
    found = first(results, role)
    if found is None:
        return {}
    trace = found.trace()
    return {f"{role.key}_{name}": window_mean(trace, span) for name, span in windows.items()}


def _clone(results: Results, windows: dict[str, tuple[float, float] | None]) -> dict:
    """The SPGD clone (controller.ai.supervised): J in the AI's windows, the fit's hold-out R^2."""
    found = first(results, Role.CLONE)
    if found is None:
        return {}
    out = _windows(results, Role.CLONE, windows)
    fit = found.summary.get("supervised") or {}
    if fit.get("r2_control_holdout"):
        out["clone_r2_control_holdout"] = float(np.mean(fit["r2_control_holdout"]))
    if fit.get("r2_holdout_tilt"):
        out["clone_r2_holdout_tilt"] = float(np.mean(fit["r2_holdout_tilt"]))
        out["clone_r2_train_tilt"] = float(np.mean(fit["r2_train_tilt"]))
    if "teacher_mean_metric" in fit:
        out["clone_teacher_mean_metric"] = fit["teacher_mean_metric"]
    out.update({k.replace("ai_", "clone_", 1): v for k, v in _diagnostics(found, "ai").items()
                if k.endswith("_inference")})
    return out


def _zernike_pair(results: Results) -> dict:
    """Figures 8, 9: AI (Zernike) against no compensation, the focus held, SPGD and the SPGD clone,
    in the AI's training and inference windows."""
    ai, none = first(results, Role.LEARNER), first(results, Role.OPEN)
    step = ai.summary["time_step_s"]
    ai_trace, none_trace = ai.trace(), none.trace()
    train, inference = phase_span(ai_trace, "train", step), phase_span(ai_trace, "inference", step)
    coefficients, names = zernike_coefficients(ai_trace)
    end_train = int(np.flatnonzero(ai_trace.phase_mask("train"))[-1]) if ai_trace.phase_mask("train").any() else -1
    windows = {"train": train, "inference": inference}
    out = {
        "ai_train": phase_mean(ai_trace, "train"),
        "ai_inference": phase_mean(ai_trace, "inference"),
        "none_train": window_mean(none_trace, train),
        "none_inference": window_mean(none_trace, inference),
        "none_all": _mean(none_trace.metric),
        **_windows(results, Role.FOCUS, windows),
        **_windows(results, Role.SPGD, windows),
        **_windows(results, Role.CENTROID, windows),
        **_clone(results, windows),
        "ai_final": float(ai_trace.metric[-1]),
        "none_final": float(none_trace.metric[-1]),
        "switch_s": ai.summary["switch_s"],
        "train_window_s": train,
        "inference_window_s": inference,
        "zernike_end_of_training": dict(zip(names[:3], coefficients[end_train, :3].tolist(), strict=True)),
        "zernike_final": dict(zip(names[:3], coefficients[-1, :3].tolist(), strict=True)),
        "ai_parameters": ai.summary["controller_status"].get("parameters"),
        **_diagnostics(ai, "ai"),
        **inference_detail(ai, "ai"),
        **_gradient(results),
    }
    out["ai_inference_over_train"] = _ratio(out["ai_inference"], out["ai_train"])
    return out


def fig10(results: Results) -> dict:
    """SPGD (iterate, hold), AI soft and aggressive (train, inference), no compensation, the focus held and
    the SPGD clone in the same windows."""
    spgd, none = first(results, Role.SPGD), first(results, Role.OPEN)
    step = spgd.summary["time_step_s"]
    spgd_trace, none_trace = spgd.trace(), none.trace()
    on, off = phase_span(spgd_trace, "iterate", step), phase_span(spgd_trace, "hold", step)
    windows = {"on": on, "off": off}
    out = {
        "spgd_on": phase_mean(spgd_trace, "iterate"), "spgd_off": phase_mean(spgd_trace, "hold"),
        "none_on": window_mean(none_trace, on), "none_off": window_mean(none_trace, off),
        **_windows(results, Role.FOCUS, windows),
        **_windows(results, Role.CENTROID, windows),
        **_clone(results, windows),
        "switch_s": spgd.summary["switch_s"],
    }
    for strategy in ("soft", "aggressive"):
        ai = learner(results, strategy)
        trace = ai.trace()
        out[f"ai_{strategy}_train"] = phase_mean(trace, "train")
        out[f"ai_{strategy}_inference"] = phase_mean(trace, "inference")
        out[f"ai_{strategy}_final"] = float(trace.metric[-1])
        out[f"ai_{strategy}_min_inference"] = (float(np.min(trace.metric[trace.phase_mask("inference")]))
                                               if trace.phase_mask("inference").any() else None)
        out[f"ai_{strategy}_learning_rate"] = ai.summary["controller_status"].get("learning_rate")
        out.update(_diagnostics(ai, f"ai_{strategy}"))
        out.update(inference_detail(ai, f"ai_{strategy}"))
    out.update(_gradient(results))
    if "gradient_train" in out:
        out["gradient_train_vs_spgd"] = _ratio(out["gradient_train"], out["spgd_on"])
        out["gradient_inference_vs_spgd"] = _ratio(out["gradient_inference"], out["spgd_on"])
    out["ai_soft_train_vs_spgd"] = _ratio(out["ai_soft_train"], out["spgd_on"])
    out["ai_aggressive_train_vs_spgd"] = _ratio(out["ai_aggressive_train"], out["spgd_on"])
    out["ai_soft_inference_vs_spgd"] = _ratio(out["ai_soft_inference"], out["spgd_on"])
    return out


def fig11(results: Results) -> dict:
    """Per (Cn2, wind): no compensation, the focus held, SPGD, AI training and inference, the combined
    SPGD + AI (section 2.4) and the SPGD clone; AI relative to SPGD."""
    points = []
    windows = {}

    def condition(group: str) -> tuple[float, float]:
        plant = first(results, Role.OPEN, group).spec.plant
        return plant["cn2"], plant["wind_speed_m_s"]

    for group in sorted({r.spec.group for r in results.values()}, key=condition):
        none, spgd, ai = (first(results, role, group) for role in (Role.OPEN, Role.SPGD, Role.LEARNER))
        step = ai.summary["time_step_s"]
        ai_trace, none_trace = ai.trace(), none.trace()
        train, inference = phase_span(ai_trace, "train", step), phase_span(ai_trace, "inference", step)
        spgd_trace = spgd.trace()
        p = {
            "group": group, "cn2": none.spec.plant["cn2"], "wind_m_s": none.spec.plant["wind_speed_m_s"],
            "none": window_mean(none_trace, train), "none_inference_window": window_mean(none_trace, inference),
            "spgd": phase_mean(spgd_trace, "iterate"),
            "ai_train": phase_mean(ai_trace, "train"), "ai_inference": phase_mean(ai_trace, "inference"),
        }
        focus = first(results, Role.FOCUS, group)
        if focus is not None:
            p["focus"] = window_mean(focus.trace(), train)
            p["focus_inference_window"] = window_mean(focus.trace(), inference)
        combined = first(results, Role.COMBINED, group)
        if combined is not None:
            p["ai_spgd_train"] = phase_mean(combined.trace(), "train")
            p["ai_spgd_inference"] = phase_mean(combined.trace(), "inference")
            p["ai_spgd_train_vs_spgd"] = _ratio(p["ai_spgd_train"], p["spgd"])
            p["ai_spgd_inference_vs_spgd"] = _ratio(p["ai_spgd_inference"], p["spgd"])
        clone = first(results, Role.CLONE, group)
        if clone is not None:
            trace = clone.trace()
            p["clone_train"] = window_mean(trace, train)
            p["clone_inference"] = window_mean(trace, inference)
            p["clone_inference_vs_spgd"] = _ratio(p["clone_inference"], p["spgd"])
        centroid = first(results, Role.CENTROID, group)
        if centroid is not None:
            p["centroid"] = window_mean(centroid.trace(), inference)
        gradient = first(results, Role.GRADIENT, group)
        if gradient is not None:
            p["gradient_train"] = phase_mean(gradient.trace(), "train")
            p["gradient_inference"] = phase_mean(gradient.trace(), "inference")
            p["gradient_inference_vs_spgd"] = _ratio(p["gradient_inference"], p["spgd"])
            p.update(inference_detail(gradient, "gradient"))
        p["ai_train_vs_spgd"] = _ratio(p["ai_train"], p["spgd"])
        p["ai_inference_vs_spgd"] = _ratio(p["ai_inference"], p["spgd"])
        p.update(_diagnostics(ai, "ai"))
        p.update(inference_detail(ai, "ai"))
        points.append(p)
        windows = {"train_window_s": train, "inference_window_s": inference}
    out = {
        "points": points,
        "ai_train_vs_spgd": _range([p["ai_train_vs_spgd"] for p in points]),
        "ai_inference_vs_spgd": _range([p["ai_inference_vs_spgd"] for p in points]),
        **windows,
    }
    for key in ("ai_spgd_train_vs_spgd", "ai_spgd_inference_vs_spgd", "clone_inference_vs_spgd",
                "gradient_inference_vs_spgd"):
        if any(key in p for p in points):
            out[key] = _range([p.get(key) for p in points])
    return out


def transfer(results: Results) -> dict:
    """Per training seed: each learner's inference on its training screens (warm, after training) and, from a cold
    start, on every test condition, beside no compensation, SPGD and the centroid law on the same screens; each
    learner's test J over its cold ``same``-screen J, and its margin over the centroid law. Then over seeds
    (:func:`aggregate`), with the train and test seeds named."""
    from powerbeam.experiments.definitions import TRANSFER_LEARNERS, TRANSFER_TESTS

    per_seed: dict[int, dict] = {}
    for r in in_group(results, "train"):
        numbers = per_seed.setdefault(r.spec.seed, {"train_seed": r.spec.seed, "test_seeds": {}})
        numbers[f"{r.spec.role.key}_train"] = phase_mean(r.trace(), "train")
        numbers[f"{r.spec.role.key}_inference_trained_screens"] = phase_mean(r.trace(), "inference")
    for test, (offset, _change) in TRANSFER_TESTS.items():
        for r in in_group(results, test):
            numbers = per_seed.get(r.spec.seed - offset)  # a test run's seed is its training seed + the offset
            if numbers is None:
                continue
            kind = r.spec.role.key
            numbers[f"{kind}_{test}"] = _mean(r.trace().metric)
            numbers["test_seeds"][test] = r.spec.seed
            if r.spec.role in TRANSFER_LEARNERS:
                numbers.update(inference_detail(r, f"{kind}_{test}"))
        for numbers in per_seed.values():
            for key in (role.key for role in TRANSFER_LEARNERS):
                if test != "same" and f"{key}_{test}" in numbers:
                    numbers[f"{key}_{test}_over_same"] = _ratio(numbers[f"{key}_{test}"], numbers.get(f"{key}_same"))
                    centroid = numbers.get(f"centroid_{test}")
                    if centroid is not None:
                        numbers[f"{key}_{test}_minus_centroid"] = numbers[f"{key}_{test}"] - centroid
    return aggregate(dict(sorted(per_seed.items())))


def by_seed(results: Results) -> dict[int, Results]:
    """The results split by run seed, in seed order."""
    out: dict[int, Results] = {}
    for name, r in results.items():
        out.setdefault(r.spec.seed, {})[name] = r
    return dict(sorted(out.items()))


def aggregate(per_seed: dict[int, dict]) -> dict:
    """Numbers over seeds: every number the mean over seeds (lists of points element by element), every
    other value the first seed's; plus ``seeds``, ``per_seed`` and ``ranges`` (min, max, mean, count of
    each top-level number and of each point's numbers, keyed ``<key>`` and ``<point group>/<key>``)."""
    seeds = list(per_seed)
    first = per_seed[seeds[0]]
    if len(seeds) == 1:
        return {**first, "seeds": seeds}
    ranges: dict[str, dict] = {}

    def number(v) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    def merge(values: list, path: tuple):
        head = values[0]
        if isinstance(head, dict):
            return {k: merge([v.get(k) if isinstance(v, dict) else None for v in values], (*path, k)) for k in head}
        if isinstance(head, list) and head and isinstance(head[0], dict):
            return [merge([v[i] for v in values], (*path[:-1], str(head[i].get("group", i))))
                    for i in range(len(head))]
        if number(head) and all(number(v) or v is None for v in values):
            r = _range(values)
            if len(path) <= 2:
                ranges["/".join(path)] = r
            return r["mean"]
        return head

    out = merge([per_seed[s] for s in seeds], ())
    out["seeds"] = seeds
    out["per_seed"] = {str(s): v for s, v in per_seed.items()}
    out["ranges"] = ranges
    return out


def per_seed_analysis(analysis: Callable[[Results], dict]) -> Callable[[Results], dict]:
    """An analysis applied to each seed's runs, then :func:`aggregate`."""

    def run(results: Results) -> dict:
        out = aggregate({seed: analysis(group) for seed, group in by_seed(results).items()})
        if "points" in out:
            # Ranges over the points of the seed-averaged numbers (not means of per-seed ranges).
            for key in ("ai_train_vs_spgd", "ai_inference_vs_spgd", "ai_spgd_train_vs_spgd",
                        "ai_spgd_inference_vs_spgd", "clone_inference_vs_spgd", "gradient_inference_vs_spgd"):
                if key in out:
                    out[key] = _range([p.get(key) for p in out["points"]])
        return out

    return run


ANALYSES: dict[str, Callable[[Results], dict]] = {
    "fig6": fig6, "fig8": per_seed_analysis(_zernike_pair), "fig9": per_seed_analysis(_zernike_pair),
    "fig10": per_seed_analysis(fig10), "fig11": per_seed_analysis(fig11), "transfer": transfer,
}
