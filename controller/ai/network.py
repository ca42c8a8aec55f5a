"""The AI controller's deep neural network U(I, u, J; alpha), paper section 2.2 (figure 4).

Topology: the input is a window of N_ws grey-scale PVA images, shape (1, N_ws, Nx, Ny)
(batch 1, time N_ws); three time-distributed convolution + max-pooling layers
extract features; the flattened features are concatenated with the metric J_t and
the previous controller output u_{t-1} (and the SPGD part w in the combined mode of
section 2.4); a stateful GRU of 10K units follows; then two time-distributed dense
tanh layers of 6K units and a linear dense output of K units.

The paper gives no convolution widths; the defaults here (8, 16, 16 channels, an
8 x 8 first kernel with stride 8, then 3 x 3 kernels, pools 2/2/2) make 4 x 4 x 16
features of a 256 x 256 image at about 0.3 ms per image on one CPU core. The paper
also quotes P ~ 6e4 parameters for K = 57, which a 570-unit GRU alone exceeds by far
(its recurrent matrix has 3 * 570^2 ~ 1e6 entries): :func:`parameter_count` reports
the real number (1.85e6 here), and the ``compact`` topology preset
(controller.ai.config) is a network near 6e4 parameters.

Options beyond the literal topology (all off by default; the tracking scenario's
defaults use them, see controller/ai/README.md): an incremental output
U = u_{t-1} + dense output, running standardization of the CNN features and of the
last dense layer, no output bias, GRU inputs without u_{t-1} or J, and the initial
bias of the GRU's update gate.

Two replicas share one set of weights (section 2.3): :class:`InferenceReplica` runs
N_ws = 1 with the hidden state carried from step to step, :class:`TrainingReplica`
re-runs a buffered window of N_ws steps with gradients. Both call the same
:class:`ControlNetwork`, so the weights are shared by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from controller.ai.gru import gru_sequence


@dataclass(frozen=True)
class TopologySpec:
    """Widths of the network of section 2.2 for one rig (every size explicit)."""

    image_shape: tuple[int, int]
    num_outputs: int
    num_extra_inputs: int
    conv_channels: tuple[int, ...] = (8, 16, 16)
    conv_kernels: tuple[int, ...] = (8, 3, 3)
    conv_strides: tuple[int, ...] = (8, 1, 1)
    pool_sizes: tuple[int, ...] = (2, 2, 2)
    gru_units: int = 0
    dense_units: int = 0
    dense_layers: int = 2
    output: str = "absolute"
    """``absolute``: U = linear output (section 2.2); ``increment``: U = u_{t-1} + linear output."""
    feature_norm_steps: int = 0
    """Horizon (steps) of the running CNN-feature standardization; 0: features enter the GRU raw."""
    head_norm_steps: int = 0
    """Horizon (steps) of the running standardization of the last dense layer's output; 0: none."""
    output_bias: bool = True
    """Whether the linear output layer has a bias."""
    control_input: bool = True
    """Whether the GRU sees u_{t-1} (and w) (section 2.2: it does)."""
    metric_input: bool = True
    """Whether the GRU sees J_t (section 2.2: it does)."""
    update_gate_bias: float | None = None
    """Initial bias of the GRU's update gate z (h' = (1 - z) n + z h); None: PyTorch's default init."""

    def __post_init__(self) -> None:
        n = len(self.conv_channels)
        if not (len(self.conv_kernels) == len(self.conv_strides) == len(self.pool_sizes) == n):
            raise ValueError("conv_channels, conv_kernels, conv_strides and pool_sizes need the same length")
        if min(self.gru_units, self.dense_units, self.num_outputs) < 1:
            raise ValueError("gru_units, dense_units and num_outputs must be >= 1")
        if self.output not in ("absolute", "increment"):
            raise ValueError(f"output must be 'absolute' or 'increment', got {self.output!r}")
        if self.num_extra_inputs < 1 + self.num_outputs:
            raise ValueError("the extra inputs must hold J_t and u_{t-1}")


def _feature_extractor(spec: TopologySpec) -> nn.Sequential:
    layers: list[nn.Module] = []
    in_ch = 1
    for ch, k, s, p in zip(spec.conv_channels, spec.conv_kernels, spec.conv_strides, spec.pool_sizes, strict=True):
        layers.append(nn.Conv2d(in_ch, ch, k, stride=s, padding=k // 2))
        layers.append(nn.ReLU())
        if p > 1:
            layers.append(nn.MaxPool2d(p))
        in_ch = ch
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


class FeatureStandardizer(nn.Module):
    """Running centring and global scaling of the CNN features, f' = (f - mean) / sqrt(sum var + floor^2).

    Why: ReLU/max-pool features of a spot are dominated by their mean (norm ~1) while
    their change with the spot's position is a few percent of it, so the gradient
    estimate of eq. (ts) mostly trains an input-independent output (a memorized
    trajectory) and hardly the image -> control relation. Centring the features on
    their running mean makes the position information the part the GRU sees. The
    statistics are exponential moving averages over ``steps`` steps, observed by the
    inference replica while training is on and frozen otherwise (like BatchNorm's
    running statistics); they are buffers, saved with the weights. The floor
    (1e-2 of the mean's norm) bounds the gain while the statistics are young.
    """

    def __init__(self, size: int, steps: int) -> None:
        super().__init__()
        self.rate = 1.0 / steps
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.zeros(size))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def observe(self, features: torch.Tensor) -> None:
        """Fold one step's features (1, F) into the running statistics (no host synchronization)."""
        w = torch.clamp(1.0 / (self.count + 1.0), min=self.rate)
        delta = features[0] - self.mean
        self.mean.add_(w * delta)
        self.var.mul_(1.0 - w).addcmul_(delta, delta, value=(w * (1.0 - w)))
        self.count.add_(1.0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        scale = torch.sqrt(self.var.sum() + (1e-2 * self.mean.norm()).square() + 1e-12)
        return (features - self.mean) / scale


class ControlNetwork(nn.Module):
    """CNN -> (features, J, u_prev[, w]) -> stateful GRU -> dense tanh x 2 -> linear K (section 2.2)."""

    def __init__(self, spec: TopologySpec, zero_init_output: bool = True) -> None:
        super().__init__()
        self.spec = spec
        self.features = _feature_extractor(spec)
        try:
            with torch.no_grad():
                self.num_features = int(self.features(torch.zeros(1, 1, *spec.image_shape)).shape[1])
        except RuntimeError as exc:  # torch's "Output size is too small" for a kernel or pool larger than its input
            raise ValueError(f"the convolution stack (kernels {spec.conv_kernels}, strides {spec.conv_strides}, "
                             f"pools {spec.pool_sizes}) does not fit a {spec.image_shape} image") from exc
        if self.num_features < 1:
            raise ValueError(f"the convolution stack leaves no features of a {spec.image_shape} image")
        self.standardizer = (
            FeatureStandardizer(self.num_features, spec.feature_norm_steps) if spec.feature_norm_steps > 0 else None
        )
        # The scalars are laid out [J, u_{t-1}(, w)]; the GRU reads the slice the spec asks for.
        first = 0 if spec.metric_input else 1
        last = spec.num_extra_inputs if spec.control_input else 1
        self._gru_extra = slice(first, max(first, last))
        self.gru = nn.GRU(self.num_features + max(0, last - first), spec.gru_units)
        if spec.update_gate_bias is not None:
            h = spec.gru_units
            with torch.no_grad():
                # Gate order r, z, n: a negative z bias shortens the GRU's memory of past inputs.
                self.gru.bias_ih_l0[h : 2 * h].fill_(spec.update_gate_bias)
                self.gru.bias_hh_l0[h : 2 * h].zero_()
        dense: list[nn.Module] = []
        width = spec.gru_units
        for _ in range(spec.dense_layers):
            dense += [nn.Linear(width, spec.dense_units), nn.Tanh()]
            width = spec.dense_units
        self.dense = nn.Sequential(*dense)
        self.head_standardizer = FeatureStandardizer(width, spec.head_norm_steps) if spec.head_norm_steps > 0 else None
        self.output = nn.Linear(width, spec.num_outputs, bias=spec.output_bias)
        if zero_init_output:
            # u_0 = 0 (sections 2.3, 2.4): the untrained network commands nothing, and the
            # first updates move the output from zero instead of from a random offset.
            nn.init.zeros_(self.output.weight)
            if self.output.bias is not None:
                nn.init.zeros_(self.output.bias)

    def initial_state(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """GRU hidden state of a fresh run, shape (1, 1, gru_units), in the weights' dtype."""
        return torch.zeros(1, 1, self.spec.gru_units, device=device, dtype=self.output.weight.dtype)

    def forward(
        self, images: torch.Tensor, extra: torch.Tensor, state: torch.Tensor, observe: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Outputs U_t (N, K) and the final GRU state for N time steps of one batch.

        ``images`` (N, 1, Nx, Ny) are the time-distributed CNN inputs, ``extra`` (N, E)
        the per-step scalars [J_t, u_{t-1}(, w)], ``state`` (1, 1, H) the GRU state before the first step;
        ``observe`` folds the (single step's) features into the running feature statistics first.
        """
        features = self.features(images)
        if self.standardizer is not None:
            if observe:
                self.standardizer.observe(features)
            features = self.standardizer(features)
        sequence = torch.cat((features, extra[:, self._gru_extra]), dim=1)
        hidden, final = gru_sequence(self.gru, sequence, state)
        head = self.dense(hidden)
        if self.head_standardizer is not None:
            if observe:
                self.head_standardizer.observe(head)
            head = self.head_standardizer(head)
        out = self.output(head)
        if self.spec.output == "increment":
            out = out + extra[:, 1 : 1 + self.spec.num_outputs]
        return out, final


def parameter_count(module: nn.Module) -> int:
    """P, the number of trainable parameters alpha."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class InferenceReplica:
    """The N_ws = 1 replica (section 2.3): one step per call, hidden state carried between calls."""

    def __init__(self, network: ControlNetwork, device: torch.device) -> None:
        self.network = network
        self.state = network.initial_state(device)
        self.observing = False
        """Update the running feature statistics on each step (while training)."""

    def reset(self) -> None:
        self.state.zero_()

    @torch.inference_mode()
    def step(self, image: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        """U(I_t, u_{t-1}, J_t; alpha) for one step, shape (1, K); advances the hidden state."""
        # The state and the statistics are ordinary tensors updated in place, so the training
        # replica can still read them (copies into the window) under autograd.
        out, final = self.network(image, extra, self.state, observe=self.observing)
        self.state.copy_(final)
        return out


class TrainingReplica:
    """The N_ws-step replica (section 2.3): re-runs a buffered window from its initial state with gradients."""

    def __init__(self, network: ControlNetwork) -> None:
        self.network = network

    def outputs(self, images: torch.Tensor, extra: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """U_tau(alpha) for the window's steps, shape (N_ws, K), differentiable in alpha."""
        out, _ = self.network(images, extra, state)
        return out


def build_network(spec: TopologySpec, seed: int, zero_init_output: bool = True) -> ControlNetwork:
    """A network initialized from ``seed`` alone (on CPU, so every device starts from the same weights)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ControlNetwork(spec, zero_init_output)


def describe_topology(network: ControlNetwork) -> dict[str, int | Sequence[int]]:
    """Layer widths and the real parameter count, for logs and reports."""
    spec = network.spec
    return {
        "image": spec.image_shape,
        "conv_channels": spec.conv_channels,
        "features": network.num_features,
        "gru_units": spec.gru_units,
        "dense_units": spec.dense_units,
        "outputs": spec.num_outputs,
        "parameters": parameter_count(network),
    }
