"""The paper's numerical experiments (section 3: figures 6, 8, 9, 10, 11) on the project's own plant and controllers.

Each run goes through ``powerbeam.loop.run_inprocess`` (lockstep, the frame stream of a
two-process run) with an MCAP recording; an experiment writes PNG figures in the paper's
layout and a ``summary.json`` of its numbers, and resumes after an interruption.

Modules: ``spec`` (a run as data), ``definitions`` (the experiments and their presets),
``control`` (SPGD switched off), ``recording`` (MCAP), ``trace`` (the series for figures),
``runner`` (one run: loop, recording, progress, resume), ``sweep`` (runs in parallel),
``analysis`` (the numbers), ``figures`` (matplotlib), ``experiment`` (one experiment end to end),
``estimate`` (run time from measured per-exchange costs), ``cli`` (``powerbeam experiment``).
"""

from powerbeam.experiments.definitions import EXPERIMENTS, PRESETS, runs
from powerbeam.experiments.spec import ExperimentError, RunSpec

__all__ = ["EXPERIMENTS", "PRESETS", "ExperimentError", "RunSpec", "run_experiment", "runs"]


def run_experiment(*args, **kwargs):
    """powerbeam.experiments.experiment.run_experiment (imported on use: it pulls in matplotlib and torch)."""
    from powerbeam.experiments.experiment import run_experiment as run

    return run(*args, **kwargs)
