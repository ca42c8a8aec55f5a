"""A replay buffer of probes for the probe-regression learner (beyond the paper: its section 4's future work).

Section 4 names what the paper's online training lacks: its data is the last N_ws steps,
overwritten after each update (batch 1, no replay, consecutive and so correlated samples).
Replaying the paper's own update would diverge: eq. (ts) pushes the output along a stored
dJ du whatever the output already is, so the same sample pushes again at every replay. A
replayed target must stay valid however often it is seen: here every probe is stored as
what it measured, (I_t, [J_t, x_t], h_t; du_t, dJ_t), and the learner fits dJ ~ G(I, x, J) . du
(controller.ai.regression), which a converged G no longer moves.

Storage is preallocated on the controller's device at construction (a ring of ``capacity``
probes; the oldest is overwritten when full). A probe is written in two parts because its
increment is known one exchange after its inputs: :meth:`stage` copies the step's inputs
and perturbation into the next slot, :meth:`commit` adds dJ and makes the slot part of the
buffer. Minibatches are drawn uniformly over the committed probes by the buffer's own
seeded generator, so a run is reproducible bit for bit and the draws do not touch the
controller's other random streams.
"""

from __future__ import annotations

import torch


class ReplayError(RuntimeError):
    """A probe committed without being staged, or a minibatch asked of an empty buffer."""


class ProbeReplay:
    """Ring of ``capacity`` probes (I, extra, GRU state, du, dJ) on one device; uniform minibatches."""

    def __init__(
        self, capacity: int, image_shape: tuple[int, int], num_extra: int, num_outputs: int, state_size: int,
        device: torch.device, dtype: torch.dtype = torch.float32, seed: int = 0,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        options = dict(device=device, dtype=dtype)
        self.images = torch.zeros(capacity, 1, *image_shape, **options)
        self.extra = torch.zeros(capacity, num_extra, **options)
        self.states = torch.zeros(capacity, state_size, **options)
        self.perturbations = torch.zeros(capacity, num_outputs, **options)
        self.increments = torch.zeros(capacity, **options)
        self.count = 0
        self.stored = 0
        """Probes committed since construction (``count`` stops at ``capacity``)."""
        self._head = 0
        self._staged = False
        self._generator = torch.Generator(device=device)
        self._generator.manual_seed(seed)

    def stage(self, image: torch.Tensor, extra: torch.Tensor, state: torch.Tensor, perturbation: torch.Tensor) -> None:
        """Copy a step's inputs, the GRU state before it and its perturbation du into the next slot."""
        slot = self._head
        self.images[slot].copy_(image.reshape(self.images.shape[1:]))
        self.extra[slot].copy_(extra.reshape(-1))
        self.states[slot].copy_(state.reshape(-1))
        self.perturbations[slot].copy_(perturbation.reshape(-1))
        self._staged = True

    def commit(self, increment: float) -> None:
        """The staged probe's dJ: the slot joins the buffer (overwriting the oldest probe when full)."""
        if not self._staged:
            raise ReplayError("a probe's increment committed before its inputs were staged")
        self.increments[self._head] = increment
        self._head = (self._head + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)
        self.stored += 1
        self._staged = False

    def discard(self) -> None:
        """Forget a staged probe (its increment will not come: training switched off, a safe frame)."""
        self._staged = False

    def sample(self, batch: int) -> torch.Tensor:
        """Indices of ``batch`` probes drawn uniformly, with replacement, from the committed ones."""
        if self.count == 0:
            raise ReplayError("a minibatch asked of an empty replay buffer")
        return torch.randint(self.count, (batch,), generator=self._generator, device=self.images.device)

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(images, extra, states, perturbations, increments) of the probes at ``index``."""
        return (self.images[index], self.extra[index], self.states[index], self.perturbations[index],
                self.increments[index])

    def clear(self) -> None:
        self.count = 0
        self._head = 0
        self._staged = False
