"""The AI conditioning's ablations (docs/results.md, "Ablation" and figure 10's probes), one run per row.

Each row is one soft AI run of a figure's fast beam with the experiments' in-process runner, on a *tuning*
seed (>= 100: these numbers choose defaults and are not results). Figure 8 (400 ms of training, 200 ms of
inference by default): the ``image`` conditioning with one of its changes removed, or the ``paper-literal``
network with one change added. Figure 10 (the channels, 1200 ms + 400 ms): the channel probes against the
modal probes (``probe_basis = "zernike"``) and the network's widths, alone and together. A row's settings
are AI settings (the same fields ``--set controller.<field>=...`` takes). Finished rows are kept (the
runner resumes), so the script can be rerun to add rows.

    python3 scripts/ablation.py --seed 101 --out ablation_runs [--rows without-keras,literal+keras]
    python3 scripts/ablation.py --figure fig10 --seed 101 --rows widths,zernike-probes
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from powerbeam.experiments.definitions import AI_ZERNIKE_SOFT, IMAGE_CHANNELS, IMAGE_ZERNIKE, MODAL_PROBES, ms, runs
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

CHANNELS = dict(IMAGE_CHANNELS, strategy="soft")
"""Figure 10's soft AI (image conditioning: channel probes 0.2 / 0.03, the network 10K / 6K = 570 / 342 wide)."""
WIDE = dict(gru_units=570, dense_units=342)

FIG10_ROWS: dict[str, tuple[str, dict]] = {
    "channels": ("image conditioning: channel probes 0.2 / 0.03, 570 / 342 wide", dict(CHANNELS)),
    "modal": ("modal probes 0.08 / 0.01 alone (570 / 342)", dict(CHANNELS, **MODAL_PROBES, **WIDE)),
    "modal-0.2": ("modal probes 0.2 / 0.03 (570 / 342)",
                  dict(CHANNELS, **WIDE, probe_basis="zernike", a_sigma=0.2, b_sigma=0.03)),
    "widths": ("widths 10Q / 6Q = 140 / 84 alone (channel probes)", dict(CHANNELS, gru_units=140, dense_units=84)),
    "zernike-probes": ("modal probes + widths 140 / 84 (`--probes zernike`)", dict(CHANNELS, **MODAL_PROBES)),
}
FIGURES = {"fig8": ("ai-soft-zernike", ROWS, 400.0, 200.0), "fig10": ("ai-soft-s", FIG10_ROWS, 1200.0, 400.0)}
"""Per figure: the AI spec the rows replace the settings of, its rows, the default training / inference ms."""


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
    parser.add_argument("--figure", choices=sorted(FIGURES), default="fig8")
    parser.add_argument("--seed", type=int, default=101)
    parser.add_argument("--train-ms", type=float, help="training window (fig8 400, fig10 1200)")
    parser.add_argument("--infer-ms", type=float, help="inference window (fig8 200, fig10 400)")
    parser.add_argument("--rows", help="comma-separated row names (default all): fig8 " + ", ".join(ROWS)
                        + "; fig10 " + ", ".join(FIG10_ROWS))
    parser.add_argument("--out", default="ablation_runs")
    args = parser.parse_args()
    if args.seed < 100:
        parser.error("ablation rows tune: use a seed >= 100 (seeds 1-3 are for reporting)")
    prefix, rows, train_ms, infer_ms = FIGURES[args.figure]
    names = [r for r in (args.rows or ",".join(rows)).split(",") if r]
    unknown = [r for r in names if r not in rows]
    if unknown:
        parser.error(f"unknown rows {unknown} for {args.figure}; choose from {', '.join(rows)}")
    base = next(s for s in runs(args.figure, "fast", args.seed) if s.name.startswith(prefix))
    train_ms = train_ms if args.train_ms is None else args.train_ms
    infer_ms = infer_ms if args.infer_ms is None else args.infer_ms
    train, total = ms(train_ms), ms(train_ms + infer_ms)
    out = Path(args.out)
    results = {}
    tag = "" if args.figure == "fig8" else f"{args.figure}-"  # figure 8's rows keep their earlier names
    for name in names:
        label, settings = rows[name]
        # Frames every 1000th (commands all): 20 000 fast-beam frames are 320 MB a row.
        spec = replace(base, name=f"{tag}{name}-s{args.seed}", steps=total, train_steps=train,
                       settings=settings, record_every=1000)
        result = run_spec(spec, out, threads=1, progress=True)
        results[name] = {"label": label, "wall_s": result.summary["wall_s"], **row_numbers(result.summary)}
        r = results[name]
        print(f"| {label} | {_fmt(r['train'])} | {_fmt(r['inference'])} | {_fmt(r['tilt_train'])} / "
              f"{_fmt(r['tilt_inference'])} | {_fmt(r['image_share'])} | {_fmt(r['dead'])} | "
              f"{_fmt(r['probe_rule'])} |", flush=True)
    (out / f"ablation-{tag}s{args.seed}.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
