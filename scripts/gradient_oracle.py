"""The probe-regression learner on figure 10's turbulence, with an oracle for its fitted gradient.

Issue 33's diagnosis tool (docs/results.md, "Issue 33"). It trains ``ai-gradient`` on the fast beam (infinite
screens, 4 m/s, Cn2 = 1e-15: figure 10) for ``--train`` steps, then runs ``--infer`` steps of pure inference,
and prints one JSON line per run: J in training, in inference, by quarters of it, its lowest value, and the
loop gain. With ``--oracle-every N`` it also prints, every N inference steps, how the learner's fitted
gradient G compares with the true one: the emulator evaluates J for many commands through the same
turbulence at one instant (plant.beam.BeamRig.measure_batch), so the true gradient is a central difference
over the controller's coordinates (step ``--h``). The ablation rows of docs/results.md are its output.

    python3 scripts/gradient_oracle.py --seed 101 --train 8000 --infer 4000 --set gradient_basis=zernike \\
        [--oracle-every 250] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from controller.registry import build_controller
from plant.scenarios import make_rig, parse_overrides
from powerbeam.loop import run_inprocess
from protocol.messages import FrameFlag

FIGURE_10 = dict(screens="infinite", wind_speed_m_s=4.0, cn2=1e-15, fft_threads=1)
LEARNER = dict(space="channels", channel_scale="aperture", a_sigma=0.2, b_sigma=0.03, strategy="soft",
               diagnostics_every=50)
"""The learner's settings of the experiments (definitions.GRADIENT_CHANNELS without the tuned ones)."""


def true_gradient(rig, space, control: np.ndarray, t: float, h: float) -> np.ndarray:
    """dJ/dx by central differences over every coordinate of ``space``, all through the turbulence at ``t``."""
    x = space.from_rig(control)
    d = x.size
    shifted = np.concatenate([x + h * np.eye(d), x - h * np.eye(d)])
    metrics, _ = rig.measure_batch(np.array([space.to_rig(v) for v in shifted]), t)
    return (metrics[:d] - metrics[d:]) / (2 * h)


def compare(fitted: np.ndarray, truth: np.ndarray, gradient_map: np.ndarray | None) -> dict[str, float]:
    """Correlation and size ratio of the fitted gradient with the truth (projected on the modes, if modal)."""
    if gradient_map is not None:
        truth = gradient_map @ np.linalg.lstsq(gradient_map, truth, rcond=None)[0]
    return {"corr": float(np.corrcoef(fitted, truth)[0, 1]),
            "norm_ratio": float(np.linalg.norm(fitted) / np.linalg.norm(truth)),
            "true_norm": float(np.linalg.norm(truth))}


def run(seed: int, train: int, infer: int, settings: dict, oracle_every: int = 0, h: float = 0.02,
        say=print) -> dict:
    """Train, infer, and report (module docstring); oracle lines go to ``say`` as they come."""
    rig = make_rig("beam", preset="fast", rig_name="beam", seed=seed, overrides=FIGURE_10)
    ctl = build_controller("ai-gradient", rig.describe(), {**LEARNER, "train_exchanges": 2 * train, **settings},
                           seed=seed)
    metrics: list[float] = []

    def on_frame(frame, _command) -> None:
        if frame.flags & FrameFlag.PROBE:
            return
        metrics.append(frame.metric)
        step = len(metrics) - 1 - train
        if oracle_every <= 0 or step < 0 or step % oracle_every:
            return
        algorithm = ctl.algorithm
        # The step the learner just took from this frame's x, unscaled: its fitted gradient P G (or G).
        x = ctl.space.from_rig(frame.control)
        kappa = ctl.loop_bound.kappa if ctl.loop_bound is not None else 1.0
        fitted = (algorithm.x - x * (1.0 - ctl.config.gradient_leak)) / (kappa * algorithm.step_scale(frame.metric))
        fitted = fitted * ctl.fit.output_scale
        truth = true_gradient(rig, ctl.space, frame.control, frame.sim_time_s, h)
        say(json.dumps({"inference_step": step, "J": round(frame.metric, 4),
                        **{k: round(v, 4) for k, v in compare(fitted, truth, ctl.gradient_map).items()}}))

    run_inprocess(rig, ctl, 2 * train + infer, on_frame=on_frame)
    j = np.asarray(metrics)
    inference = j[train:]
    report = ctl.diagnostics_report()["summary"]
    return {"seed": seed, "train_steps": train, "inference_steps": infer, "settings": settings,
            "train": float(j[:train].mean()), "inference": float(inference.mean()),
            "inference_quarters": [float(q.mean()) for q in np.array_split(inference, 4)],
            "lowest": float(inference.min()), "loop_gain": report.get("loop_gain"),
            "fit_loss": ctl.status().get("fit_loss")}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=101)
    parser.add_argument("--train", type=int, default=8000, help="training steps (two exchanges each)")
    parser.add_argument("--infer", type=int, default=4000, help="pure-inference steps")
    parser.add_argument("--set", dest="items", action="append", default=[], metavar="KEY=VALUE",
                        help="an AIConfig setting of the learner (repeatable)")
    parser.add_argument("--oracle-every", type=int, default=0, help="inference steps between oracle lines (0: none)")
    parser.add_argument("--h", type=float, default=0.02, help="finite-difference step (controller coordinates)")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.seed, args.train, args.infer, parse_overrides(args.items), args.oracle_every, args.h)))


if __name__ == "__main__":
    main()
