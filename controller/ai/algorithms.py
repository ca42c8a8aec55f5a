"""The AI controller's inference-and-training algorithms (paper sections 2.3 and 2.4) as lockstep exchanges.

x denotes the controller's coordinates (controller.space); every command sent is
u = to_rig(x). One "step" is one time step t of the paper.

- :class:`TwoStep`, eq. (ts). Training on: APPLY x_t -> (I_t, J_t); MEASURE x_t + du_t
  -> J_{t+1/2}; buffer (I_t, J_t, x_t; du_t; (gamma_t / a_sigma) dJ_t), update alpha when the
  window is due; x_{t+1} = U(I_t, x_t, J_t) -> APPLY. Two exchanges per step, like SPGD.
  Training off: one APPLY per step, x_{t+1} = U(I_t, x_t, J_t).
- :class:`OneStep`, eq. (os). Every exchange is one APPLY of w_{t+1} = x_{t+1} + du_{t+1}
  (du = 0 with training off); with I_{t+1}, J_{t+1} measured at w_{t+1} it buffers
  (I_{t+1}, J_{t+1}, x_{t+1}; w_{t+1} - x_t; (gamma_{t+1} / a_sigma) (J_{t+1} - J_t)) and infers
  x_{t+2} = U(I_{t+1}, x_{t+1}, J_{t+1}). The network's u_{t-1} input is its own previous output
  (section 2.2 and step (1) of the algorithm; eq. (os) writes w there). The paper starts
  from J_0 = 0; the first increment J_1 - J_0 measures no perturbation and is skipped.
- :class:`CombinedSPGD`, section 2.4: u_t = w_t + v_t. SPGD (controller.spgd, composed)
  perturbs and updates w: APPLY u_t -> J_t; MEASURE u_t + du_t -> J_{t+1/2};
  w_{t+1} = w_t + gamma_t dJ_t du_t; with training on, buffer (I_t, J_t, v_t, w_{t+1}; du_t;
  (gamma_t / a_sigma) dJ_t); v_{t+1} = U(I_t, v_t, w_{t+1}, J_t) -> APPLY w_{t+1} + v_{t+1}.
  With training off SPGD keeps running (``ai_spgd_inference="spgd"``, the paper's listing)
  or w is held and each step is one APPLY (``"hold"``).
- ``gradient`` (beyond the paper): :class:`controller.ai.gradient.ProbeRegression`, the probe-regression
  learner (SPGD while it trains, a fitted gradient in inference).

With a loop-gain bound (``loop_gain_bound``, controller.ai.loopgain) the two-step algorithm's inference
step is x_{t+1} = x_t + kappa (U - x_t), kappa keeping its tilt-gain ratio at or below the bound.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from controller.ai.gradient import ProbeRegression
from controller.ai.probing import observe
from controller.base import Action
from protocol.messages import CommandKind, Frame

if TYPE_CHECKING:
    from controller.ai.controller import AIController


class TwoStep:
    """Eq. (ts): perturb-and-probe like SPGD, the gradient estimate trains the network (section 2.3)."""

    def __init__(self, ctl: AIController) -> None:
        self.ctl = ctl
        self.x = np.zeros(ctl.space.dimension)
        self.metric = 0.0
        self._awaiting_probe = False

    def start(self) -> Action:
        self._awaiting_probe = False
        return Action(self.ctl.space.to_rig(self.x), CommandKind.APPLY)

    def step(self, frame: Frame) -> Action:
        ctl = self.ctl
        if self._awaiting_probe:
            self._awaiting_probe = False
            d_metric = frame.metric - self.metric
            gamma = ctl.gain(self.metric)
            p = ctl.perturbations
            ctl.learner.record(p.du, ctl.update_weight(gamma, d_metric, p.sigma, self.metric), self.metric)
            return self._advance()
        du = observe(self, frame)
        if du is not None:
            self._awaiting_probe = True
            return Action(ctl.space.to_rig(self.x + du), CommandKind.MEASURE)
        return self._advance()

    def _advance(self) -> Action:
        ctl = self.ctl
        if ctl.loop_bound is not None and not ctl.step_training:
            # Inference with a loop-gain bound (controller.ai.loopgain): x_{t+1} = x_t + kappa (U - x_t).
            x = self.x
            kappa = ctl.loop_gain(lambda outputs: outputs - x)
            self.x = x + kappa * (ctl.infer(kappa) - x)
        else:
            self.x = ctl.infer()
        ctl.end_step()
        return Action(ctl.space.to_rig(self.x), CommandKind.APPLY)


class OneStep:
    """Eq. (os): the perturbation rides on the control trajectory, one APPLY per step (section 2.3)."""

    def __init__(self, ctl: AIController) -> None:
        self.ctl = ctl
        d = ctl.space.dimension
        self.x = np.zeros(d)
        self.x_previous = np.zeros(d)
        self.w = np.zeros(d)
        self.metric = 0.0
        self._first = True

    def start(self) -> Action:
        ctl = self.ctl
        self._first = True
        self.metric = 0.0
        ctl.learner.set_extra(0.0, self.x)
        return self._advance()

    def step(self, frame: Frame) -> Action:
        ctl = self.ctl
        if ctl.config.feedback == "applied":
            # The frame holds x + du; the network's own part, clamped as the rig would clamp it.
            self.x = ctl.applied(self.x)
        ctl.learner.load_image(frame.image)
        ctl.learner.set_extra(frame.metric, self.x)
        if ctl.step_training and not self._first:
            gamma = ctl.gain(frame.metric)
            weight = ctl.update_weight(gamma, frame.metric - self.metric, ctl.perturbations.sigma, self.metric)
            ctl.learner.record(self.w - self.x_previous, weight, frame.metric)
        ctl.end_step()
        self._first = False
        self.metric = frame.metric
        return self._advance()

    def _advance(self) -> Action:
        ctl = self.ctl
        x_next = ctl.infer()
        self.x_previous, self.x = self.x, x_next
        if ctl.begin_step():
            self.w = self.x + ctl.perturbations.draw_at(self.metric)
        else:
            self.w = self.x.copy()
        return Action(ctl.space.to_rig(self.w), CommandKind.APPLY)


class CombinedSPGD:
    """Section 2.4: u = w + v, SPGD on w, the network's output v trained by the same gradient estimate."""

    def __init__(self, ctl: AIController) -> None:
        self.ctl = ctl
        self.v = np.zeros(ctl.space.dimension)
        self.metric = 0.0
        self._awaiting_probe = False

    def start(self) -> Action:
        self._awaiting_probe = False
        w = self.ctl.spgd.start().control
        return Action(self.ctl.space.to_rig(w + self.v), CommandKind.APPLY)

    def step(self, frame: Frame) -> Action:
        ctl = self.ctl
        spgd = ctl.spgd
        if self._awaiting_probe:
            self._awaiting_probe = False
            w_next = spgd.step(frame).control  # SPGD's update of w
            ctl.learner.set_extra(self.metric, self.v, w_next)
            if ctl.step_training:
                d_metric = frame.metric - self.metric
                weight = ctl.update_weight(ctl.gain(self.metric), d_metric, spgd.sigma, self.metric)
                ctl.learner.record(spgd.du, weight, self.metric)
            return self._advance(w_next)
        self.metric = frame.metric
        if ctl.config.feedback == "applied":
            self.v = ctl.space.from_rig(frame.control) - spgd.u
        ctl.learner.load_image(frame.image)
        training = ctl.begin_step()
        if training or ctl.config.ai_spgd_inference == "spgd":
            probe = spgd.step(frame).control  # w_t + du_t
            self._awaiting_probe = True
            return Action(ctl.space.to_rig(probe + self.v), CommandKind.MEASURE)
        ctl.learner.set_extra(self.metric, self.v, spgd.u)
        return self._advance(spgd.u.copy())

    def _advance(self, w: np.ndarray) -> Action:
        self.v = self.ctl.infer()
        self.ctl.end_step()
        return Action(self.ctl.space.to_rig(w + self.v), CommandKind.APPLY)


ALGORITHMS = {"two_step": TwoStep, "one_step": OneStep, "ai_spgd": CombinedSPGD, "gradient": ProbeRegression}
