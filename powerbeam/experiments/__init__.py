"""The paper's numerical experiments (section 3: figures 6, 8-11) and the transfer test on the project's own plant.

Each run goes through ``powerbeam.loop.run_inprocess`` (lockstep, the frame stream of a
two-process run) with an MCAP recording; an experiment writes PNG figures in the paper's
layout and a ``summary.json`` of its numbers, and resumes after an interruption.

Modules: ``spec`` (a run as data), ``definitions`` (the experiments and their presets),
``control`` (SPGD switched off), ``recording`` (MCAP), ``trace`` (the series for figures),
``runner`` (one run: loop, recording, progress, resume), ``sweep`` (runs in parallel),
``analysis`` (the numbers), ``figures`` (matplotlib), ``experiment`` (one experiment end to end),
``estimate`` (run time from measured per-exchange costs), ``cli`` (``powerbeam experiment``).

``EXPERIMENTS``: ``fig6``, ``fig8``, ``fig9``, ``fig10``, ``fig11``, ``transfer`` (beyond the paper: a trained
network in pure inference on fresh screens; its test runs load a train run's network, ``network_from``);
``PRESETS``: ``tiny`` (tests, seconds), ``fast`` (beam preset ``fast``, this 2-core CPU in minutes),
``paper`` (beam preset ``paper``, the paper's durations and sweep). With the ``image`` conditioning figures 8-11 add the
focus held (``focus-*``), SPGD from the focus (``spgd-*``) and the SPGD clone (``clone-*``, a
run with a ``teacher``: the AI network fitted to that SPGD run's recording, then inference only), the
centroid law (``centroid-*``) and the probe-regression learner (``gradient-*``, ``ai-gradient``),
and figure 11 the combined SPGD + AI (``ai-spgd-*``); ``paper-literal`` is the run list of the
section 2.2 network as the earlier experiments had it. Each run states its ``role`` (spec.Role: open, focus,
spgd, centroid, clone, learner, combined, gradient); the analysis and the figures find runs by role and group,
never by name. ``--ai KEY=VALUE`` (``runs(..., ai_settings=)``)
sets a field of controller.ai.config.AIConfig on every learning run (the pure AI, the combined mode, the
probe-regression learner, the clone),
into ``<out>/<preset>-ai-KEY=VALUE/...``. Results and the comparison with the paper: docs/results.md.

Output (``<out>/<preset>-paper-literal/...`` for that conditioning):
``<out>/<preset>/<experiment>/summary.json`` (numbers, the paper's statements, per-run means per
phase, wall times, machine; with several seeds means with ``per_seed`` and ``ranges``),
``<figure>.png``, and ``runs/<run>/`` with ``recording.mcap`` (every command, frames every
``record_every``-th, the rig description on ``info``, phase switches on ``powerbeam/<rig>/phase``
as JSON ``{sim_time_s, phase, frame_seq}``; opens with ``powerbeam report``), ``trace.npz`` (per
APPLY frame: time, J, control, phase, the spot's centroid), ``summary.json`` (an AI run's diagnostics summary under
``diagnostics``, a clone run's fit under ``supervised``), ``diagnostics.json`` (AI runs: the
sampled series), ``network.pt`` (every learning run: the trained network at its end; clone runs: the
fitted one; transfer test runs: the one they loaded; ``AIController.load``) and
``config.toml`` (the run as a powerbeam.config.RunConfig: ``powerbeam run --config
runs/<run>/config.toml`` re-runs it over Zenoh, frame for frame in lockstep; ``config.json`` if a
setting is None). A run whose ``summary.json`` holds the same spec is finished and skipped on the
next invocation (resume); anything else in its directory is redone from the start.
``powerbeam experiment NAME --estimate`` times a few exchanges of each kind of run and prints the
estimated CPU time of the whole experiment instead of running it.
"""

from powerbeam.experiments.definitions import EXPERIMENTS, PRESETS, runs
from powerbeam.experiments.spec import ExperimentError, Role, RunSpec

__all__ = ["EXPERIMENTS", "PRESETS", "ExperimentError", "Role", "RunSpec", "run_experiment", "runs"]


def run_experiment(*args, **kwargs):
    """powerbeam.experiments.experiment.run_experiment (imported on use: it pulls in matplotlib and torch)."""
    from powerbeam.experiments.experiment import run_experiment as run

    return run(*args, **kwargs)
