"""The network side of the AI controller: inputs in, outputs out, windows buffered and trained.

One :class:`Learner` owns the network (section 2.2), its inference and training
replicas (section 2.3), the N_ws-step buffer and the weight update (section 2.5),
and preallocated device tensors for the inputs, so a control step allocates
nothing on the device. The algorithms (controller.ai.algorithms) decide what goes
in and when to update.

Image normalization: each image is divided by its own maximum (``image_norm="peak"``)
so the CNN always sees a [0, 1] spot shape whatever the transmitted power or the
sensor's units; the brightness information is not lost, it is the metric J_t, which
is a separate input. ``image_norm="none"`` passes the sensor values through.
"""

from __future__ import annotations

import numpy as np
import torch

from controller.ai.network import ControlNetwork, InferenceReplica, TopologySpec, build_network
from controller.ai.training import OptimizerName, WeightUpdate, make_optimizer
from controller.ai.window import TrainingWindow


class Learner:
    """Network, replicas, window and optimizer for one rig; all buffers allocated here, once."""

    def __init__(
        self,
        spec: TopologySpec,
        *,
        seed: int,
        device: str,
        window: int,
        update_every: int,
        optimizer: OptimizerName,
        learning_rate: float,
        momentum: float,
        smoothness_gain: float,
        l2_gain: float,
        image_norm: str = "peak",
        zero_init_output: bool = True,
        init: str = "torch",
        output_init_gain: float = 1.0,
        credit: str = "next",
        network: ControlNetwork | None = None,
        dtype: torch.dtype = torch.float32,
        a_learning_rate: float = 0.0,
    ) -> None:
        self.device = torch.device(device)
        self.dtype = dtype
        self.network = (network or build_network(spec, seed, zero_init_output, init=init,
                                                output_gain=output_init_gain)).to(device=self.device, dtype=dtype)
        self.spec = spec
        self.inference = InferenceReplica(self.network, self.device)
        self.window = TrainingWindow(
            window, spec.image_shape, spec.num_extra_inputs, spec.num_outputs, spec.gru_units, self.device, dtype
        )
        self.update_every = update_every
        self.update = WeightUpdate(
            self.network,
            make_optimizer(self.network, optimizer, learning_rate, momentum, l2_gain),
            smoothness_gain,
            previous_output=slice(1, 1 + spec.num_outputs),
        )
        self.learning_rate = learning_rate
        self.a_learning_rate = a_learning_rate
        self.last_learning_rate = learning_rate
        """The optimizer's step of the last update (learning_rate + a_learning_rate (1 - J) of its window)."""
        self._metrics = np.zeros(window)
        self._metric_slot = 0
        self.image_norm = image_norm
        self.image = torch.zeros(1, 1, *spec.image_shape, device=self.device, dtype=dtype)
        self.extra = torch.zeros(1, spec.num_extra_inputs, device=self.device, dtype=dtype)
        self._extra_host = torch.zeros(1, spec.num_extra_inputs, dtype=dtype)
        self._perturbation_host = torch.zeros(spec.num_outputs, dtype=dtype)
        self._perturbation = torch.zeros(spec.num_outputs, device=self.device, dtype=dtype)
        if credit not in ("next", "applied"):
            raise ValueError(f"credit must be 'next' or 'applied', got {credit!r}")
        self.credit = credit
        # Inputs and GRU state of the last inference: the output that computed the control now applied.
        self._applied_image = torch.zeros_like(self.image)
        self._applied_extra = torch.zeros_like(self.extra)
        self._applied_state = torch.zeros_like(self.inference.state)
        self._has_applied = False
        self._since_update = 0
        self.updates = 0
        self.diagnostics = None
        """A controller.ai.diagnostics.Diagnostics to report sampled updates to (None: off)."""
        self.measure_every = 1
        """Updates between those measured for the diagnostics."""

    def reset_state(self) -> None:
        """A fresh run: zero GRU state, empty window, zero inputs (the weights are kept)."""
        self.inference.reset()
        self.window.clear()
        self.image.zero_()
        self.extra.zero_()
        self._has_applied = False
        self._since_update = 0

    def load_image(self, image: np.ndarray) -> None:
        """Copy a sensor image into the network input, normalized (module docstring)."""
        if image.shape != self.spec.image_shape:
            raise ValueError(f"image of shape {image.shape}, the network was built for {self.spec.image_shape}")
        src = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
        self.image.view(self.spec.image_shape).copy_(src)
        if self.image_norm == "peak":
            peak = self.image.amax()
            # A dark frame stays zero instead of dividing by zero.
            self.image.div_(torch.clamp(peak, min=torch.finfo(self.dtype).tiny))

    def set_extra(self, metric: float, previous_output: np.ndarray, w: np.ndarray | None = None) -> None:
        """The scalar inputs [J_t, u_{t-1}(, w)] of the step (section 2.2; w in the combined mode, 2.4)."""
        host = self._extra_host[0]
        host[0] = metric
        k = previous_output.shape[0]
        host[1 : 1 + k].copy_(torch.from_numpy(previous_output))
        if w is not None:
            host[1 + k :].copy_(torch.from_numpy(w))
        self.extra.copy_(self._extra_host)

    def infer(self) -> np.ndarray:
        """U(I_t, u_{t-1}, J_t; alpha) on the loaded inputs (float64, length K); advances the GRU state."""
        if self.credit == "applied":
            self._applied_image.copy_(self.image)
            self._applied_extra.copy_(self.extra)
            self._applied_state.copy_(self.inference.state)
            self._has_applied = True
        return self.inference.step(self.image, self.extra)[0].to("cpu", torch.float64).numpy()

    def perturbation(self, du: np.ndarray) -> torch.Tensor:
        """du copied to the device through preallocated buffers (overwritten by the next call)."""
        self._perturbation_host.copy_(torch.from_numpy(du))
        self._perturbation.copy_(self._perturbation_host)
        return self._perturbation

    def record(self, perturbation: np.ndarray, weight: float, metric: float = 0.0) -> bool:
        """Buffer a step with its du and (gamma / a_sigma) dJ; update alpha when due. True if updated.

        ``metric`` is the step's J_t; with ``a_learning_rate`` > 0 the update's step is
        learning_rate + a_learning_rate (1 - mean J of the window) (controller.ai.config).

        ``credit="next"`` (eqs. (ts), (os) as written) buffers the loaded inputs, the output
        U(I_t, u_t, J_t) that computes the next control: call before :meth:`infer` of the same
        step, so the buffered GRU state is the one before it. ``credit="applied"`` (eq. (08)
        with U_t = u_t, section 1.4) buffers the inputs of the last inference, the output that
        computed the control whose gradient du and dJ estimate.
        """
        if self.credit == "applied":
            if not self._has_applied:
                return False
            image, extra, state = self._applied_image, self._applied_extra, self._applied_state
        else:
            image, extra, state = self.image, self.extra, self.inference.state
        self.window.push(image, extra, self.perturbation(perturbation), weight, state)
        self._metrics[self._metric_slot] = metric
        self._metric_slot = (self._metric_slot + 1) % self._metrics.shape[0]
        self._since_update += 1
        if self.window.full and self._since_update >= self.update_every:
            if self.a_learning_rate > 0:
                rate = max(0.0, self.learning_rate + self.a_learning_rate * (1.0 - float(self._metrics.mean())))
                for group in self.update.optimizer.param_groups:
                    group["lr"] = rate
                self.last_learning_rate = rate
            measure = self.diagnostics is not None and self.updates % self.measure_every == 0
            measured = self.update(self.window, measure)
            if measured is not None:
                self.diagnostics.update(*measured)
            self._since_update = 0
            self.updates += 1
            return True
        return False

    def restart_window(self) -> None:
        """Forget buffered steps (training resumed after a pause: their GRU states are stale)."""
        self.window.clear()
        self._since_update = 0
        self._metric_slot = 0
