"""The GRU recurrence of the network (section 2.2) with a window-batched backward pass.

Same equations and parameters as ``torch.nn.GRU`` (one layer, gate order r, z, n):

    r = sigma(W_ir x + b_ir + W_hr h + b_hr),  z = sigma(W_iz x + b_iz + W_hz h + b_hz),
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn)),  h' = (1 - z) * n + z * h.

Why a custom autograd function: PyTorch's CPU GRU backward forms one outer product per
time step for each weight matrix and adds them up; for a 570-unit GRU those are 4 MB
each. Here the input projection is one matrix product over the whole window, and the
weight gradients are one product each over the stacked per-step gate gradients, which
roughly halves the training update of the paper-sized network on CPU.
"""

from __future__ import annotations

import torch
from torch import nn


class _GRUSequence(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):  # noqa: D102 - autograd protocol
        steps, size = x.shape[0], h0.shape[-1]
        gi = torch.addmm(b_ih, x, w_ih.t())
        h = h0.reshape(1, size)
        previous = x.new_empty(steps, size)
        gates = x.new_empty(steps, 3, size)  # r, z, n
        hidden_n = x.new_empty(steps, size)  # W_hn h + b_hn
        out = x.new_empty(steps, size)
        for t in range(steps):
            previous[t] = h[0]
            gh = torch.addmm(b_hh, h, w_hh.t())[0]
            rz = torch.sigmoid(gi[t, : 2 * size] + gh[: 2 * size])
            r, z = rz[:size], rz[size:]
            n = torch.tanh(gi[t, 2 * size :] + r * gh[2 * size :])
            h = (n + z * (h[0] - n)).unsqueeze(0)
            gates[t, 0], gates[t, 1], gates[t, 2] = r, z, n
            hidden_n[t] = gh[2 * size :]
            out[t] = h[0]
        ctx.save_for_backward(x, w_ih, w_hh, previous, gates, hidden_n)
        return out, h.reshape(h0.shape)

    @staticmethod
    def backward(ctx, grad_out, grad_final):  # noqa: D102 - autograd protocol
        x, w_ih, w_hh, previous, gates, hidden_n = ctx.saved_tensors
        steps, size = previous.shape
        d_gi = x.new_empty(steps, 3 * size)
        d_gh = x.new_empty(steps, 3 * size)
        carry = grad_final.reshape(size).clone() if grad_final is not None else x.new_zeros(size)
        for t in range(steps - 1, -1, -1):
            dh = carry + grad_out[t] if grad_out is not None else carry
            r, z, n = gates[t, 0], gates[t, 1], gates[t, 2]
            dn = dh * (1 - z) * (1 - n * n)
            dz = dh * (previous[t] - n) * z * (1 - z)
            dr = dn * hidden_n[t] * r * (1 - r)
            d_gi[t, :size], d_gi[t, size : 2 * size], d_gi[t, 2 * size :] = dr, dz, dn
            d_gh[t, :size], d_gh[t, size : 2 * size], d_gh[t, 2 * size :] = dr, dz, dn * r
            carry = dh * z + d_gh[t] @ w_hh
        grad_x = d_gi @ w_ih if ctx.needs_input_grad[0] else None
        grad_h0 = carry.reshape(1, 1, size) if ctx.needs_input_grad[1] else None
        return grad_x, grad_h0, d_gi.t() @ x, d_gh.t() @ previous, d_gi.sum(0), d_gh.sum(0)


def gru_sequence(gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a one-layer ``nn.GRU``'s parameters over a sequence ``x`` (N, I) from ``h0`` (1, 1, H).

    Returns the hidden states (N, H) and the final state (1, 1, H), as ``gru(x[:, None], h0)`` does.
    """
    return _GRUSequence.apply(x, h0, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
