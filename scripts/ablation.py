"""The AI conditioning's ablation on figure 8's plant (docs/results.md, "Ablation"), one run per row.

Each row is one AI run of figure 8's fast beam (400 ms of training, 200 ms of inference by default) with
the experiments' in-process runner, on a *tuning* seed (>= 100: these numbers choose defaults and are not
results). A row is the ``image`` conditioning with one of its changes removed, or the ``paper-literal``
network with one change added, given as AI settings (the same fields ``--set controller.<field>=...``
takes). Finished rows are kept (the runner resumes), so the script can be rerun to add rows.

    python3 scripts/ablation.py --seed 101 --out ablation_runs [--rows without-keras,literal+keras]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from powerbeam.experiments.definitions import AI_ZERNIKE_SOFT, IMAGE_ZERNIKE, ms, runs
from powerbeam.experiments.runner import run_spec

LITERAL = dict(AI_ZERNIKE_SOFT)
"""Figure 8's paper-literal AI (the section 2.2 network, momentum SGD at 0.1, SPGD's beam probes)."""

ROWS: dict[str, tuple[str, dict]] = {
    "image": ("`image` conditioning (all changes)", dict(IMAGE_ZERNIKE)),
    "without-keras": ("without Keras init (PyTorch's)", dict(IMAGE_ZERNIKE, init="torch")),
    "without-scaled": ("without scaled J, u_{t-1}", dict(IMAGE_ZERNIKE, input_scaling="raw")),
    "without-bound": ("without the bounded output", dict(IMAGE_ZERNIKE, output_bound=None)),
    "without-feature-norm": ("without the feature standardization", dict(IMAGE_ZERNIKE, feature_norm_steps=0)),
    "literal": ("`paper-literal` (none of the changes)", dict(LITERAL)),
    "literal+adam": ("... + Adam 1e-4, no L2", dict(LITERAL, optimizer="adam", learning_rate=1e-4, l2_gain=0.0)),
    "literal+probes": ("... + probes a_sigma 0.08 / b_sigma 0.01", dict(LITERAL, a_sigma=0.08, b_sigma=0.01)),
    "literal+spatial": ("... + spatial CNN (8 x 8 x 15, linear)",
                        dict(LITERAL, topology="spatial", conv_activation="linear")),
    "literal+keras": ("... + Keras init", dict(LITERAL, init="keras")),
    "literal+random-output": ("... + random output layer (x 0.1)",
                              dict(LITERAL, zero_init_output=False, output_init_gain=0.1)),
    "literal+focus": ("... + focused zero", dict(LITERAL, offset="focus")),
    "literal+scaled": ("... + scaled J, u_{t-1}", dict(LITERAL, input_scaling="scaled")),
    "literal+bound": ("... + bounded output", dict(LITERAL, output_bound=3.0)),
    "literal+feature-norm": ("... + feature standardization", dict(LITERAL, feature_norm_steps=500)),
}


def row_numbers(summary: dict) -> dict:
    """Training / inference J and the diagnostics of one run's summary."""
    phases = {p["name"]: p["mean_metric"] for p in summary["phases"]}
    diag = summary.get("diagnostics") or {}
    train, infer = diag.get("train", {}), diag.get("inference", {})
    return {"train": phases.get("train"), "inference": phases.get("inference"),
            "tilt_train": train.get("tilt_gain_ratio"), "tilt_inference": infer.get("tilt_gain_ratio"),
            "image_share": infer.get("image_share"), "dead": train.get("dead_features"),
            "features": train.get("features"), "probe_rule": train.get("probe_rule_ratio")}


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=101)
    parser.add_argument("--train-ms", type=float, default=400.0)
    parser.add_argument("--infer-ms", type=float, default=200.0)
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names: " + ", ".join(ROWS))
    parser.add_argument("--out", default="ablation_runs")
    args = parser.parse_args()
    if args.seed < 100:
        parser.error("ablation rows tune: use a seed >= 100 (seeds 1-3 are for reporting)")
    names = [r for r in args.rows.split(",") if r]
    unknown = [r for r in names if r not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; choose from {', '.join(ROWS)}")
    base = next(s for s in runs("fig8", "fast", args.seed) if s.name.startswith("ai-soft-zernike"))
    train, total = ms(args.train_ms), ms(args.train_ms + args.infer_ms)
    out = Path(args.out)
    results = {}
    for name in names:
        label, settings = ROWS[name]
        # Frames every 1000th (commands all): 20 000 fast-beam frames are 320 MB a row.
        spec = replace(base, name=f"{name}-s{args.seed}", steps=total, train_steps=train, settings=settings,
                       record_every=1000)
        result = run_spec(spec, out, threads=1, progress=True)
        results[name] = {"label": label, "wall_s": result.summary["wall_s"], **row_numbers(result.summary)}
        r = results[name]
        print(f"| {label} | {_fmt(r['train'])} | {_fmt(r['inference'])} | {_fmt(r['tilt_train'])} / "
              f"{_fmt(r['tilt_inference'])} | {_fmt(r['image_share'])} | {_fmt(r['dead'])} | "
              f"{_fmt(r['probe_rule'])} |", flush=True)
    (out / f"ablation-s{args.seed}.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
