"""The probe-regression controller (``ai-gradient``, algorithm ``gradient``): an image-conditioned, denoised SPGD.

Beyond the paper: its section 4's future work (replay, batch > 1) made sound. The network is
G(I_t, x_t, J_t), an estimate of the metric's gradient along the controller's coordinates,
fitted by least squares to every probe the run measured (controller.ai.regression over
controller.ai.replay): a target that stays valid however often it is replayed.

- Training on (two exchanges per step, as SPGD and eq. (ts)): APPLY x_t -> (I_t, J_t); the step's
  inputs and GRU state and a perturbation du_t are staged; MEASURE x_t + du_t -> dJ_t, committed;
  every ``replay_every`` steps the fit takes ``replay_passes`` minibatches of ``replay_batch``
  probes; the network infers on (I_t, x_t, J_t) so its GRU state follows the run; the control is
  SPGD's own update x_{t+1} = x_t + gamma_t dJ_t du_t (section 2.1), so training keeps SPGD's
  compensation and the probes sample the states SPGD visits.
- Training off (pure inference: no probes, weights frozen, one APPLY per step):
  x_{t+1} = (1 - leak) x_t + kappa c gamma_t E[du^2](J_t) G_t (``gradient_leak``, 0 by default): the step is
  the mean of SPGD's update gamma E[dJ du] = gamma E[du du^T] grad J (E[du^2] = sigma^2 / 3 for uniform
  probes, sigma^2 for Bernoulli ones) with the fitted gradient in place of the one-sample estimate; c is
  ``gradient_gain`` and kappa the loop-gain bound (controller.ai.loopgain).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from controller.ai.probing import observe
from controller.base import Action
from protocol.messages import CommandKind, Frame

if TYPE_CHECKING:
    from controller.ai.controller import AIController


class ProbeRegression:
    """SPGD that fits G . du to its probes while it trains, and steps along G with no probes in inference."""

    def __init__(self, ctl: AIController) -> None:
        self.ctl = ctl
        self.x = np.zeros(ctl.space.dimension)
        self.metric = 0.0
        self._awaiting_probe = False
        self._since_update = 0
        # SPGD's gains (section 2.1; the settings spgd_a_gamma / spgd_b_gamma, else SPGD's defaults for the rig).
        self.a_gamma, self.b_gamma = ctl.spgd_gains(ctl.description)

    def gain(self, metric: float) -> float:
        """SPGD's gamma_t = a_gamma (1 - J_t) + b_gamma."""
        return self.a_gamma * max(1.0 - metric, 0.0) + self.b_gamma

    def start(self) -> Action:
        self._awaiting_probe = False
        self._since_update = 0
        return Action(self.ctl.space.to_rig(self.x), CommandKind.APPLY)

    def step(self, frame: Frame) -> Action:
        ctl = self.ctl
        if self._awaiting_probe:
            self._awaiting_probe = False
            d_metric = frame.metric - self.metric
            ctl.replay.commit(d_metric)
            if ctl.diagnostics is not None:
                ctl.diagnostics.probe(self.metric, d_metric)
            self._since_update += 1
            if self._since_update >= ctl.config.replay_every:
                if ctl.fit.update():
                    ctl.learner.updates += 1
                self._since_update = 0
            step = self.gain(self.metric) * d_metric * ctl.perturbations.du
            share = ctl.config.training_gradient_share
            scale = self.step_scale(self.metric)
            if share > 0:
                # On-policy data (DAgger): the fitted gradient steps too, so the probes sample the states its own
                # errors lead to, and the fit learns the gradient that corrects them.
                kappa = ctl.loop_gain(lambda outputs: scale * ctl.channel_gradient(outputs))
                gradient = ctl.channel_gradient(ctl.infer(kappa * scale))
                return self._apply(self.x + step + share * kappa * scale * gradient)
            ctl.infer(scale)  # the GRU state follows the run; the control is SPGD's
            return self._apply(self.x + step)
        du = observe(self, frame)
        if du is not None:
            learner = ctl.learner
            ctl.replay.stage(learner.image, learner.extra, learner.inference.state, ctl.perturbation_tensor(du))
            self._awaiting_probe = True
            return Action(ctl.space.to_rig(self.x + du), CommandKind.MEASURE)
        scale = self.step_scale(self.metric)
        kappa = ctl.loop_gain(lambda outputs: scale * ctl.channel_gradient(outputs))
        step = kappa * scale * ctl.channel_gradient(ctl.infer(kappa * scale))
        leak = ctl.config.gradient_leak
        return self._apply((self.x if leak == 0 else (1.0 - leak) * self.x) + step)

    def step_scale(self, metric: float) -> float:
        """c gamma(J) E[du^2](J) times the network's output scale: the inference step per unit of output."""
        ctl = self.ctl
        p = ctl.perturbations
        sigma = p.amplitude(metric)
        second_moment = sigma * sigma / 3.0 if p.distribution == "uniform" else sigma * sigma
        return ctl.config.gradient_gain * self.gain(metric) * second_moment * ctl.fit.output_scale

    def _apply(self, x: np.ndarray) -> Action:
        self.x = x
        self.ctl.end_step()
        return Action(self.ctl.space.to_rig(self.x), CommandKind.APPLY)
