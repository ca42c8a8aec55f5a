"""How far each run's applied control moves while it trains: the AI's against SPGD's, point by point.

A diagnostic of figure 11's training gap (docs/results.md, "Figure 11"): where the turbulence changes fast, a
controller keeps up only if its control moves as fast as the field it compensates. For every run directory
under RUNS (an experiment's ``runs/``, each with its ``trace.npz``) it prints the RMS over channels and
exchanges of u(t + lag) - u(t) during the training phase (after a start-up of ``--skip`` exchanges), for lags
of 2, 20 and 200 exchanges (even lags compare exchanges of the same kind of the two-step probes), and, per
point, the AI's value over SPGD's.

    python3 scripts/control_speed.py <out>/fast/fig11/runs [--skip 1000] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from powerbeam.experiments.trace import Trace

LAGS = (2, 20, 200)


def control_speed(trace: Trace, skip: int, lags: tuple[int, ...] = LAGS) -> dict[str, float]:
    """RMS of u(t + lag) - u(t) over the first phase's exchanges after ``skip``, per lag, and its mean J."""
    first = np.flatnonzero(trace.phase == 0)[skip:]
    u = trace.control[first]
    out = {f"lag_{lag}": float(np.sqrt(np.mean((u[lag:] - u[:-lag]) ** 2))) for lag in lags if u.shape[0] > lag}
    out["mean_metric"] = float(np.mean(trace.metric[first]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, help="an experiment's runs/ directory")
    parser.add_argument("--skip", type=int, default=1000, help="start-up exchanges left out (default 1000)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not args.runs.is_dir():
        parser.error(f"{args.runs} is not a directory")
    rows = {run.name: control_speed(Trace.load(run / "trace.npz"), args.skip)
            for run in sorted(args.runs.iterdir()) if (run / "trace.npz").is_file()}
    if not rows:
        parser.error(f"no run with a trace.npz under {args.runs}")
    ratios = {}
    for name in rows:
        if name.startswith("ai-") and "spgd-" + name[3:] in rows:
            spgd = rows["spgd-" + name[3:]]
            ratios[name[3:]] = {k: rows[name][k] / spgd[k] for k in rows[name] if k.startswith("lag_") and spgd[k]}
    if args.json:
        print(json.dumps({"runs": rows, "ai_over_spgd": ratios}, indent=2))
        return
    print(f"{'run':34s} " + " ".join(f"{'lag ' + str(lag):>9s}" for lag in LAGS) + f" {'mean J':>7s}")
    for name, row in rows.items():
        print(f"{name:34s} " + " ".join(f"{row.get(f'lag_{lag}', float('nan')):9.3f}" for lag in LAGS)
              + f" {row['mean_metric']:7.3f}")
    if ratios:
        print("AI / SPGD, per point:")
        for point, r in ratios.items():
            print(f"  {point:32s} " + " ".join(f"{r.get(f'lag_{lag}', float('nan')):9.2f}" for lag in LAGS))


if __name__ == "__main__":
    main()
