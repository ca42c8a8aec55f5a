"""The probe-regression learner: a network G(I, x, J) fitted to what the probes measured (beyond the paper).

The paper trains its network by pushing the output along each probe's dJ du (eq. (ts)); in
inference the output is the control itself, and what it learned of the gradient stops with
the probes. This learner reads the same probes as measurements of the metric's gradient at
the state they were taken in and fits a network to them:

    dJ_t ~ G(I_t, x_t, J_t; alpha) . du_t,       alpha = argmin sum_t (dJ_t - G_t . du_t)^2,

over minibatches drawn from a replay buffer of every probe (controller.ai.replay; batch > 1,
several passes per new window, decorrelated by uniform sampling: section 4's future work). The
target is a measurement, so a replayed probe stays valid: a fitted G that matches it gets no
gradient from it however often it is seen. Under a uniform probe of amplitude sigma the
least-squares G is the gradient of E[J | I, x, J] along the probed coordinates: an image-
conditioned, denoised estimate of what SPGD's dJ du estimates one sample at a time (section 2.1).
In inference the controller steps x <- x + c(J) G with no probes (controller.ai.gradient).

Scaling: the network's output o is G in units of ``metric_scale / probe_scale`` (dJ of 0.01 per
probe of amplitude 0.2 is o . xi ~ 1), so the loss (dJ / metric_scale - o . du / probe_scale)^2 is of
order one whatever the rig's units, and the output layer's initialization keeps its meaning.
"""

from __future__ import annotations

import torch

from controller.ai.network import ControlNetwork
from controller.ai.replay import ProbeReplay
from controller.ai.training import OptimizerName, make_optimizer

METRIC_SCALE = 0.01
"""dJ of one probe near the section 2.1 rule dJ ~ 0.01 (1 - J): the loss's unit of dJ."""


class GradientFit:
    """Fits G(I, x, J) . du to the replayed probes' dJ by least squares, ``passes`` minibatches per update."""

    def __init__(
        self, network: ControlNetwork, replay: ProbeReplay, *, batch: int, passes: int, warmup: int,
        optimizer: OptimizerName, learning_rate: float, momentum: float, l2_gain: float, probe_scale: float,
        metric_scale: float = METRIC_SCALE,
    ) -> None:
        if batch < 1 or passes < 1:
            raise ValueError(f"replay batch and passes must be >= 1, got {batch} and {passes}")
        if probe_scale <= 0 or metric_scale <= 0:
            raise ValueError("probe and metric scales must be > 0")
        self.network = network
        self.replay = replay
        self.batch = batch
        self.passes = passes
        self.warmup = max(warmup, 1)
        """Probes stored before the first update (a minibatch of one probe repeated B times teaches nothing)."""
        self.optimizer = make_optimizer(network, optimizer, learning_rate, momentum, l2_gain)
        self.probe_scale = probe_scale
        self.metric_scale = metric_scale
        self.updates = 0
        self.last_loss: torch.Tensor | None = None

    @property
    def output_scale(self) -> float:
        """G per unit of the network's output (module docstring)."""
        return self.metric_scale / self.probe_scale

    def loss(self, index: torch.Tensor) -> torch.Tensor:
        """Mean (dJ / metric_scale - o . du / probe_scale)^2 over the probes at ``index``, differentiable."""
        images, extra, states, perturbations, increments = self.replay.batch(index)
        outputs = self.network.steps(images, extra, states)
        predicted = (outputs * perturbations).sum(dim=1) / self.probe_scale
        return (increments / self.metric_scale - predicted).square().mean()

    def update(self) -> bool:
        """``passes`` optimizer steps on fresh minibatches; False (nothing done) before ``warmup`` probes."""
        if self.replay.count < self.warmup:
            return False
        for _ in range(self.passes):
            loss = self.loss(self.replay.sample(self.batch))
            self.optimizer.zero_grad(set_to_none=False)
            loss.backward()
            self.optimizer.step()
        self.last_loss = loss.detach()
        self.updates += 1
        return True
