"""The training buffer of the last N_ws steps (paper section 2.3).

Each entry holds what the weight update of eq. (ts)/(os) needs from one step: the
network's inputs (image, [J, u_prev(, w)]), the perturbation du^k and the scalar
weight (gamma_t / a_sigma) dJ_t, plus the GRU state before that step so the
training replica can re-run the window from where the inference replica began it.
Storage is preallocated on the controller's device; entries are a ring.
"""

from __future__ import annotations

import torch


class TrainingWindow:
    """Ring buffer of N_ws steps; :meth:`ordered` gives them oldest first."""

    def __init__(
        self, size: int, image_shape: tuple[int, int], num_extra: int, num_outputs: int, state_size: int,
        device: torch.device, dtype: torch.dtype = torch.float32,
    ) -> None:
        if size < 1:
            raise ValueError(f"window size N_ws must be >= 1, got {size}")
        self.size = size
        options = dict(device=device, dtype=dtype)
        self.images = torch.zeros(size, 1, *image_shape, **options)
        self.extra = torch.zeros(size, num_extra, **options)
        self.perturbations = torch.zeros(size, num_outputs, **options)
        self.weights = torch.zeros(size, **options)
        self.states = torch.zeros(size, 1, 1, state_size, **options)
        self.count = 0
        self._head = 0  # next slot to write
        self._orders = [torch.tensor([(h + i) % size for i in range(size)], device=device) for h in range(size)]

    def clear(self) -> None:
        self.count = 0
        self._head = 0

    @property
    def full(self) -> bool:
        return self.count >= self.size

    def push(
        self, image: torch.Tensor, extra: torch.Tensor, perturbation: torch.Tensor, weight: float,
        state: torch.Tensor,
    ) -> None:
        """Store one step: its inputs, its perturbation, (gamma / a_sigma) dJ and the GRU state before it."""
        slot = self._head
        self.images[slot].copy_(image.reshape(self.images.shape[1:]))
        self.extra[slot].copy_(extra.reshape(-1))
        self.perturbations[slot].copy_(perturbation.reshape(-1))
        self.weights[slot] = weight
        self.states[slot].copy_(state)
        self._head = (slot + 1) % self.size
        self.count = min(self.count + 1, self.size)

    def ordered(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(images, extra, perturbations, weights, initial state) of the full window, oldest step first."""
        if not self.full:
            raise RuntimeError(f"the window holds {self.count} of {self.size} steps")
        if self._head == 0:
            return self.images, self.extra, self.perturbations, self.weights, self.states[0]
        order = self._orders[self._head]
        return (
            self.images.index_select(0, order),
            self.extra.index_select(0, order),
            self.perturbations.index_select(0, order),
            self.weights.index_select(0, order),
            self.states[self._head],
        )
