"""The half of a two-step exchange that every probing learner shares (section 2.3, eq. (ts)): what a frame
that answers an applied control tells the learner, and whether a probe follows."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from protocol.messages import Frame

if TYPE_CHECKING:
    from controller.ai.algorithms import TwoStep
    from controller.ai.gradient import ProbeRegression


def observe(algorithm: TwoStep | ProbeRegression, frame: Frame) -> np.ndarray | None:
    """The first half of a two-step exchange (eq. (ts)): the frame's J kept, and with ``feedback = applied`` the
    control the rig applied (clamped), from which probes and the next output start; the image and the extra
    inputs loaded into the network; the perturbation du when a probe is due this step, else None."""
    ctl = algorithm.ctl
    algorithm.metric = frame.metric
    if ctl.config.feedback == "applied":
        algorithm.x = ctl.space.from_rig(frame.control)
    ctl.learner.load_image(frame.image)
    ctl.learner.set_extra(algorithm.metric, algorithm.x)
    return ctl.perturbations.draw_at(algorithm.metric) if ctl.begin_step() else None
