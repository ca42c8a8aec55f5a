"""The weight update of the AI controller: eq. (eq_08) in the forms (ts)/(os), with section 2.5's regularization.

One update is ONE backward pass of the surrogate objective over the N_ws-step window

    O(alpha) = sum_tau sum_k (gamma_tau / a_sigma) dJ_tau du_tau^k U_tau^k(alpha)
               - gamma_S sum_tau sum_k (U_tau^k(alpha) - U_{tau-1}^k(alpha))^2,

in which dJ and du are constants, so dO/dalpha of the first term is the vector-Jacobian
product sum_k (gamma / a_sigma) dJ du^k dU^k/dalpha of eq. (ts), summed over the window
(section 2.3). U_{tau-1} of the window's first step is the buffered previous output
(a constant). The L2 functional gamma_L |alpha|^2 enters as the optimizer's weight
decay 2 gamma_L, which is its gradient; the step is then

- ``sgd``: alpha += lr * grad;
- ``momentum``: g = nu g + grad, alpha += lr * g (section 2.5 with the learning rate outside g);
- ``adam``: Adam with beta1 = nu on the same gradient.

All three maximize O (they minimize -O).
"""

from __future__ import annotations

from typing import Literal

import torch

from controller.ai.network import ControlNetwork, TrainingReplica
from controller.ai.window import TrainingWindow

OptimizerName = Literal["momentum", "adam", "sgd"]


def make_optimizer(
    network: ControlNetwork, name: OptimizerName, learning_rate: float, momentum: float, l2_gain: float
) -> torch.optim.Optimizer:
    """The optimizer of section 2.5; the L2 functional is its (coupled) weight decay 2 gamma_L."""
    params = list(network.parameters())
    decay = 2.0 * l2_gain
    if name == "adam":
        factory = torch.optim.Adam
        options = dict(lr=learning_rate, betas=(momentum, 0.999), weight_decay=decay)
    elif name in ("momentum", "sgd"):
        factory = torch.optim.SGD
        options = dict(lr=learning_rate, momentum=momentum if name == "momentum" else 0.0, weight_decay=decay)
    else:
        raise ValueError(f"unknown optimizer {name!r}")
    try:
        # The fused kernels update all parameters in one pass (3-6x faster on CPU than the per-tensor loop).
        return factory(params, fused=True, **options)
    except (RuntimeError, ValueError):
        return factory(params, **options)


class WeightUpdate:
    """Updates alpha from a full :class:`TrainingWindow` (eq. (ts)/(os) + section 2.5), one backward pass each."""

    def __init__(
        self,
        network: ControlNetwork,
        optimizer: torch.optim.Optimizer,
        smoothness_gain: float,
        previous_output: slice,
    ) -> None:
        self.replica = TrainingReplica(network)
        self.optimizer = optimizer
        self.smoothness_gain = smoothness_gain
        self.previous_output = previous_output
        self.last_objective: torch.Tensor | None = None

    def surrogate(self, window: TrainingWindow) -> torch.Tensor:
        """O(alpha) over the window (module docstring), differentiable in alpha."""
        return self._surrogate(window)[0]

    def _surrogate(self, window: TrainingWindow) -> tuple[torch.Tensor, torch.Tensor]:
        images, extra, perturbations, weights, state = window.ordered()
        outputs = self.replica.outputs(images, extra, state)
        objective = (weights.unsqueeze(1) * perturbations * outputs).sum()
        if self.smoothness_gain > 0:
            previous = torch.cat((extra[:1, self.previous_output], outputs[:-1]), dim=0)
            objective = objective - self.smoothness_gain * (outputs - previous).square().sum()
        return objective, outputs

    def __call__(self, window: TrainingWindow, measure: bool = False):
        """One weight update; the objective is kept as a tensor (reading it would synchronize a GPU).

        ``measure``: also return the window's outputs before and after the update and the output
        bias change (controller.ai.diagnostics), at the cost of one more forward pass.
        """
        objective, outputs = self._surrogate(window)
        bias = self.replica.network.output.bias
        bias_before = bias.detach().clone() if measure and bias is not None else None
        self.optimizer.zero_grad(set_to_none=False)
        objective.neg().backward()
        self.optimizer.step()
        self.last_objective = objective.detach()
        if not measure:
            return None
        with torch.no_grad():
            images, extra, _, _, state = window.ordered()
            after = self.replica.outputs(images, extra, state)
        change = bias.detach() - bias_before if bias_before is not None else None
        return outputs.detach(), after, change
