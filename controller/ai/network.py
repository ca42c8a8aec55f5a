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
    conv_activation: str = "relu"
    """``relu`` after each convolution, or ``linear`` (the max-pool is then the only non-linearity)."""
    metric_scaling: tuple[float, float] = (0.0, 1.0)
    """(shift, scale) of J into the GRU: J' = (J - shift) / scale; (0.5, 0.5) maps [0, 1] to [-1, 1]."""
    control_scaling: float = 1.0
    """u_{t-1} (and w) into the GRU divided by this (controller coordinates)."""
    output_bound: float | None = None
    """U = b tanh(U_raw / b) elementwise (controller coordinates); None: unbounded."""
    increment_leak: float = 0.0
    """``increment`` output only: U = (1 - leak) u_{t-1} + dense output (0: a pure integrator)."""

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
        if self.conv_activation not in ("relu", "linear"):
            raise ValueError(f"conv_activation must be 'relu' or 'linear', got {self.conv_activation!r}")
        if self.metric_scaling[1] <= 0 or self.control_scaling <= 0:
            raise ValueError("metric and control scalings must be > 0")
        if not 0.0 <= self.increment_leak < 1.0:
            raise ValueError(f"increment_leak must be in [0, 1), got {self.increment_leak}")
        if self.output_bound is not None and self.output_bound <= 0:
            raise ValueError(f"output_bound must be > 0, got {self.output_bound}")


def _feature_extractor(spec: TopologySpec) -> nn.Sequential:
    layers: list[nn.Module] = []
    in_ch = 1
    for ch, k, s, p in zip(spec.conv_channels, spec.conv_kernels, spec.conv_strides, spec.pool_sizes, strict=True):
        layers.append(nn.Conv2d(in_ch, ch, k, stride=s, padding=k // 2))
        if spec.conv_activation == "relu":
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

    def __init__(self, spec: TopologySpec) -> None:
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
        shift = torch.zeros(spec.num_extra_inputs)
        scale = torch.full((spec.num_extra_inputs,), float(spec.control_scaling))
        shift[0], scale[0] = spec.metric_scaling
        self.register_buffer("extra_shift", shift[self._gru_extra].clone(), persistent=False)
        self.register_buffer("extra_scale", scale[self._gru_extra].clone(), persistent=False)
        self._scaled_extra = bool(torch.any(shift != 0) or torch.any(scale != 1))
        self.gru = nn.GRU(self.num_features + max(0, last - first), spec.gru_units)
        dense: list[nn.Module] = []
        width = spec.gru_units
        for _ in range(spec.dense_layers):
            dense += [nn.Linear(width, spec.dense_units), nn.Tanh()]
            width = spec.dense_units
        self.dense = nn.Sequential(*dense)
        self.head_standardizer = FeatureStandardizer(width, spec.head_norm_steps) if spec.head_norm_steps > 0 else None
        self.output = nn.Linear(width, spec.num_outputs, bias=spec.output_bias)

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
        hidden, final = gru_sequence(self.gru, torch.cat((features, self._scalars(extra)), dim=1), state)
        return self._head(hidden, extra, observe), final

    def _scalars(self, extra: torch.Tensor) -> torch.Tensor:
        scalars = extra[:, self._gru_extra]
        if self._scaled_extra:
            scalars = (scalars - self.extra_shift) / self.extra_scale
        return scalars

    def _head(self, hidden: torch.Tensor, extra: torch.Tensor, observe: bool = False) -> torch.Tensor:
        head = self.dense(hidden)
        if self.head_standardizer is not None:
            if observe:
                self.head_standardizer.observe(head)
            head = self.head_standardizer(head)
        out = self.output(head)
        if self.spec.output == "increment":
            previous = extra[:, 1 : 1 + self.spec.num_outputs]
            leak = self.spec.increment_leak
            out = out + (previous if leak == 0 else (1.0 - leak) * previous)
        if self.spec.output_bound is not None:
            bound = self.spec.output_bound
            out = bound * torch.tanh(out / bound)
        return out

    def sequences(self, images: torch.Tensor, extra: torch.Tensor, observe: bool = False) -> torch.Tensor:
        """U for B sequences of L steps at once, each from a zero GRU state (supervised training).

        ``images`` (L, B, 1, Nx, Ny), ``extra`` (L, B, E); returns (L, B, K), differentiable.
        ``observe`` folds the last step's features (and last dense layer) of each sequence into the
        running statistics first, as the inference replica does online while training.
        """
        steps, batch = images.shape[:2]
        raw = self.features(images.reshape(steps * batch, *images.shape[2:]))
        if observe and self.standardizer is not None:
            self._observe_rows(self.standardizer, raw[-batch:])
        features = self.standardizer(raw) if self.standardizer is not None else raw
        flat_extra = extra.reshape(steps * batch, -1)
        sequence = torch.cat((features, self._scalars(flat_extra)), dim=1).reshape(steps, batch, -1)
        hidden, _ = self.gru(sequence, self.initial_state(images.device).expand(1, batch, -1).contiguous())
        hidden = hidden.reshape(steps * batch, -1)
        if observe and self.head_standardizer is not None:
            self._observe_rows(self.head_standardizer, self.dense(hidden[-batch:]))
        return self._head(hidden, flat_extra).reshape(steps, batch, -1)

    @staticmethod
    @torch.no_grad()
    def _observe_rows(standardizer: FeatureStandardizer, rows: torch.Tensor) -> None:
        for row in rows.detach():
            standardizer.observe(row[None])

    @torch.no_grad()
    def variants(
        self, images: torch.Tensor, extra: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """U of B independent variants of one step from the same GRU state, and their raw CNN features.

        ``images`` (B, 1, Nx, Ny), ``extra`` (B, E), ``state`` (1, 1, H). Nothing is changed:
        no GRU state is advanced, no running statistic observed (controller.ai.diagnostics).
        """
        return self._single_steps(images, extra, state.reshape(1, -1).expand(images.shape[0], -1))

    def steps(self, images: torch.Tensor, extra: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """U of B independent single steps, each from its own GRU state, differentiable (replayed probes).

        ``images`` (B, 1, Nx, Ny), ``extra`` (B, E), ``states`` (B, H): the GRU state before each step,
        as the inference replica had it (controller.ai.replay). No statistic is observed.
        """
        return self._single_steps(images, extra, states)[0]

    def _single_steps(
        self, images: torch.Tensor, extra: torch.Tensor, states: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.features(images)
        features = self.standardizer(raw) if self.standardizer is not None else raw
        sequence = torch.cat((features, self._scalars(extra)), dim=1).unsqueeze(0)
        hidden, _ = self.gru(sequence, states.unsqueeze(0).contiguous())
        return self._head(hidden[0], extra), raw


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


def initialize(network: ControlNetwork, scheme: str = "torch", zero_output: bool = True, output_gain: float = 1.0,
               update_gate_bias: float | None = None) -> None:
    """Initial weights alpha_0 (section 2.3: a "randomly initiated DNN"), drawn from torch's global RNG.

    ``scheme="torch"`` keeps PyTorch's defaults (uniform +-1/sqrt(fan_in) weights *and biases*);
    ``"keras"`` is what the paper's TensorFlow 1.14 code starts from: glorot-uniform kernels, an
    orthogonal recurrent kernel, zero biases. Why it matters: PyTorch's random convolution biases
    leave about half the ReLU features of a beam frame dead, and the live ones vary by ~5 %;
    with zero biases none is dead (controller/ai/README.md). The output layer starts at zero
    (``zero_output``: u_0 = 0, the network commands nothing) or random, scaled by ``output_gain``.
    A zero output layer makes every hidden layer's gradient zero at first (it is the only path
    from them to U), so early training moves the output layer only.
    """
    with torch.no_grad():
        if scheme == "keras":
            for module in network.modules():
                if isinstance(module, nn.Conv2d | nn.Linear):
                    nn.init.xavier_uniform_(module.weight)
                    if module.bias is not None:
                        nn.init.zeros_(module.bias)
            # torch stores Keras' (in, 3H) kernel as (3H, in): the same glorot fans; the recurrent
            # (3H, H) with orthonormal columns is Keras' orthogonal (H, 3H) transposed.
            nn.init.xavier_uniform_(network.gru.weight_ih_l0)
            nn.init.orthogonal_(network.gru.weight_hh_l0)
            network.gru.bias_ih_l0.zero_()
            network.gru.bias_hh_l0.zero_()
        elif scheme != "torch":
            raise ValueError(f"unknown initialization {scheme!r}; choose torch or keras")
        if update_gate_bias is not None:
            h = network.spec.gru_units
            # Gate order r, z, n: a negative z bias shortens the GRU's memory of past inputs.
            network.gru.bias_ih_l0[h : 2 * h].fill_(update_gate_bias)
            network.gru.bias_hh_l0[h : 2 * h].zero_()
        if zero_output:
            nn.init.zeros_(network.output.weight)
            if network.output.bias is not None:
                nn.init.zeros_(network.output.bias)
        else:
            network.output.weight.mul_(output_gain)
            if network.output.bias is not None:
                network.output.bias.mul_(output_gain)


def build_network(spec: TopologySpec, seed: int, zero_init_output: bool = True, *, init: str = "torch",
                  output_gain: float = 1.0) -> ControlNetwork:
    """A network initialized from ``seed`` alone (on CPU, so every device starts from the same weights)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        network = ControlNetwork(spec)
        initialize(network, init, zero_init_output, output_gain, spec.update_gate_bias)
        return network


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
