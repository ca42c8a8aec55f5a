"""Settings of the AI controller (paper sections 2.2-2.6, 3.1, 3.2) and their presets.

Precedence, lowest first: field defaults < ``topology`` and ``strategy`` presets <
per-scenario defaults (``SCENARIO_DEFAULTS[scenario][conditioning][strategy]``, applied
by the factory) < explicit settings. The presets fill only what was not given.

Conditionings: ``image`` (the default) is what keeps the network's output dependent on the
PVA image (chosen by experiment on the fast beam; controller/ai/README.md), ``paper-literal``
the section 2.2 network as written (what the experiments ran before; its output ignores
the image on the beam).

Strategies (sections 3.1, 3.2):

- ``soft``: small constant learning rate (1e-3 in section 3.2), adaptive perturbations
  with mu = 1, all regularizers of section 2.5 (output smoothness S_t, L2, momentum).
- ``aggressive``: learning rate 1e-2, mu = 0.5, the output regularizer S_t only
  (no L2 and no momentum smoothing of the gradient).

Topologies (section 2.2): ``paper`` sizes the GRU 10K and the dense layers 6K
(K = the number of controller outputs: the rig's channels, or Q in Zernike space);
``compact`` is a small fixed network near 6e4 parameters for K = 57, the size the paper quotes.

Learning rate and gain: one update maximizes O = sum (gamma_t / a_sigma) dJ du U - S_t - L2
(controller.ai.training) with the optimizer's step ``learning_rate`` on the whole
gradient, gamma_t = a_gamma (1 - J_t) + b_gamma (default 1) weighting the SPGD term only.
Section 2.5 literally puts the learning rate in gamma_t and steps alpha by g itself: that
reading is ``learning_rate = 1``, ``b_gamma`` = the paper's rate, with gamma_S, gamma_L as given.

Units: the controller works in normalized coordinates x = (u - u_safe) / s, s the
per-channel ``channel_scale`` (1 by default), or in Zernike coefficients (rad RMS,
section 2.6) when ``space = "zernike"``. sigma is a perturbation amplitude (uniform
in [-sigma, sigma], as SPGD: the paper's "variance" is treated as an amplitude by its schedules).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator

Algorithm = Literal["two_step", "one_step", "ai_spgd", "gradient"]
Conditioning = Literal["image", "paper-literal"]

STRATEGY_PRESETS: dict[str, dict[str, Any]] = {
    "soft": dict(learning_rate=1e-3, mu=1.0, smoothness_gain=1e-2, l2_gain=1e-3, optimizer="momentum"),
    "aggressive": dict(learning_rate=1e-2, mu=0.5, smoothness_gain=1e-2, l2_gain=0.0, optimizer="sgd"),
}

TOPOLOGY_PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(
        conv_channels=(8, 16, 16), conv_kernels=(8, 3, 3), conv_strides=(8, 1, 1), pool_sizes=(2, 2, 2),
        gru_units=None, dense_units=None,
    ),
    "compact": dict(
        conv_channels=(4, 8, 8), conv_kernels=(5, 3, 3), conv_strides=(4, 1, 1), pool_sizes=(4, 2, 2),
        gru_units=64, dense_units=64,
    ),
    # The authors' tracking code's convolution stack (three 3 x 3 convolutions of 15 filters, each
    # followed by max-pooling) with pools chosen for the image so the final map keeps its spatial
    # layout (8 x 8 x 15 = 960 features on 64 x 64 and on 256 x 256), and section 2.2's 10K / 6K widths.
    "spatial": dict(
        conv_channels=(15, 15, 15), conv_kernels=(3, 3, 3), conv_strides=(1, 1, 1), pool_sizes="auto",
        gru_units=None, dense_units=None,
    ),
}

SPATIAL_MAP = 8
"""Side of the final feature map that ``pool_sizes="auto"`` aims at."""


def auto_pools(side: int, layers: int = 3, target: int = SPATIAL_MAP) -> tuple[int, ...]:
    """Integer pool sizes whose product brings an image of ``side`` pixels to about ``target`` (>= 4)."""
    pools = []
    remaining = max(side / target, 1.0)
    for i in range(layers):
        p = max(1, round(remaining ** (1.0 / (layers - i))))
        pools.append(p)
        remaining /= p
    return tuple(pools)


class AIConfig(BaseModel):
    """Everything that defines an AI controller run (sections 2.2-2.6); see the module docstring for presets."""

    model_config = ConfigDict(extra="forbid")

    algorithm: Algorithm = Field(
        "two_step", description="two_step (ts), one_step (os), ai_spgd (section 2.4) or gradient (the probe-regression "
        "learner, controller.ai.gradient; beyond the paper)")
    strategy: Literal["soft", "aggressive"] = "soft"
    topology: Literal["paper", "compact", "spatial"] = "paper"
    conditioning: Conditioning = Field(
        "image", description="which per-scenario defaults apply: 'image' (chosen by experiment to keep the "
        "image path open) or 'paper-literal' (section 2.2 as written; controller/ai/README.md)")

    # --- control space (section 2.6) ---
    space: Literal["channels", "zernike"] = "channels"
    zernike_order: int = Field(4, ge=1, le=10, description="N_Z; Q = (N_Z + 1)(N_Z + 2)/2 - 1")
    tilt_scaling: Literal["least_squares", "paper"] = "least_squares"
    channel_scale: list[float] | Literal["aperture"] | None = Field(
        None, description="s_k of x = (u - u_0)/s (channels space): K numbers, or 'aperture' (1 for pistons, 2/d "
        "for tilts: controller.space.aperture_scale)")
    offset: Literal["safe", "focus"] = Field(
        "safe", description="u_0, the command at x = 0: the rig's safe command (u_0 = 0 of section 2.3) or the "
        "geometric focus on the target (controller.space)")

    # --- training schedule ---
    train_exchanges: int | None = Field(
        None, ge=0, validation_alias=AliasChoices("train_exchanges", "train_iterations"),
        description="command/frame exchanges with training on, then inference only (None: always train; "
        "train_iterations, its old name, is read too: networks saved before the rename load)")
    window: int = Field(4, ge=1, description="N_ws, steps per training window (section 2.3)")
    update_every: int | None = Field(None, ge=1, description="steps between weight updates (None: N_ws)")

    # --- perturbations and gains (sections 2.1, 2.3) ---
    learning_rate: float = Field(1e-3, ge=0, description="optimizer step on the gradient of the objective")
    a_learning_rate: float = Field(
        0.0, ge=0, description="the step follows the metric: learning_rate + a_learning_rate (1 - J), J the mean of "
        "the update's window (gamma_t's schedule of eq. (ts) put on the step, where Adam's normalization would "
        "cancel it on the gradient; 0: a constant step)")
    a_sigma: float = Field(0.1, ge=0, description="perturbation amplitude sigma = a_sigma (1 - J)^mu + b_sigma")
    b_sigma: float = Field(0.01, ge=0)
    mu: float = Field(1.0, ge=0)
    a_gamma: float = Field(0.0, ge=0, description="gamma_t = a_gamma (1 - J) + b_gamma, the gain of eq. (ts)")
    b_gamma: float = Field(1.0, ge=0)
    normalize_by: Literal["a_sigma", "sigma_t"] = Field(
        "a_sigma", description="divide dJ du by a_sigma (eqs. (ts), (os)) or by sigma_t (eq. (08))"
    )
    perturbation: Literal["uniform", "bernoulli"] = "uniform"
    probe_basis: Literal["space", "zernike"] = Field(
        "space", description="draw the probes du per coordinate of the control space (sections 2.1, 2.3), or, on "
        "the channels, as the Q Zernike modes of zernike_order mapped onto them (du = sigma xi R / s, xi per mode): "
        "the probes of a Zernike-space network on a network that outputs the K channels, its widths 10Q / 6Q "
        "(the modes it can learn) unless gru_units / dense_units say otherwise (beyond the paper)")
    credit: Literal["next", "applied"] = Field(
        "next",
        description="train U(I_t, u_t, J_t), the output computing u_{t+1} (eqs. (ts), (os) as written), or the "
        "output that computed the probed control u_t (eq. (08) with U_t = u_t)",
    )
    spgd_a_gamma: float | None = Field(
        None, ge=0, description="ai_spgd: a_gamma of the SPGD part w (section 2.4); gradient: of the SPGD it runs "
        "while it trains (None: SPGD's own default for the rig and space, controller.spgd)")
    spgd_b_gamma: float | None = Field(None, ge=0, description="ai_spgd and gradient: b_gamma of that SPGD")
    ai_spgd_inference: Literal["spgd", "hold"] = Field(
        "spgd", description="ai_spgd with training off: keep SPGD on w (section 2.4) or hold w"
    )

    # --- the probe-regression learner (algorithm gradient; controller.ai.gradient, beyond the paper) ---
    replay_capacity: int = Field(8192, ge=1, description="probes the replay buffer keeps (the oldest overwritten)")
    replay_batch: int = Field(32, ge=1, description="probes per minibatch of the least-squares fit")
    replay_passes: int = Field(1, ge=1, description="minibatches per fit update")
    replay_every: int = Field(16, ge=1, description="training steps (probes) between fit updates")
    replay_warmup: int = Field(256, ge=1, description="probes stored before the first fit update")
    gradient_basis: Literal["space", "zernike"] = Field(
        "space", description="what G spans: every coordinate of the control space, or (on the channels) the Q "
        "Zernike modes of zernike_order, the gradient along the modes the PVA image shows (tilt, focus, ...), "
        "fitted to the channel probes projected on them (10Q / 6Q wide unless gru_units / dense_units say)")
    gradient_leak: float = Field(
        0.0, ge=0, lt=1, description="gradient learner in inference: x <- (1 - leak) x + step, a pull towards x = 0 "
        "(the offset, the focus) that bounds the drift an inexact G integrates (0: none)")
    gradient_gain: float = Field(
        1.0, gt=0, description="c of the inference step x <- x + c gamma(J) E[du^2](J) G: 1 is the mean of SPGD's "
        "update with the fitted gradient G in place of its one-probe estimate")

    training_gradient_share: float = Field(
        0.0, ge=0, description="gradient learner while training: the control step is SPGD's update plus this share of "
        "the inference step (on-policy data, so the probes see the states the fitted gradient leads to; 0: SPGD only)")

    # --- the inference loop gain (controller.ai.loopgain, beyond the paper) ---
    loop_gain_bound: float | Literal["auto", "off"] = Field(
        "auto", description="the largest tilt-gain ratio the inference step may have (kappa scales it down); "
        "'auto': 1 (deadbeat) for the gradient learner, off for the paper's algorithms (their documented numbers); "
        "applies to two_step and gradient")
    loop_gain_every: int = Field(10, ge=1, description="inference steps between loop-gain measurements")

    # --- regularization (section 2.5) ---
    smoothness_gain: float = Field(1e-2, ge=0, description="gamma_S of the output functional S_t")
    l2_gain: float = Field(1e-3, ge=0, description="gamma_L of the L2 functional")
    optimizer: Literal["momentum", "adam", "sgd"] = "momentum"
    momentum: float = Field(0.9, ge=0, lt=1, description="nu (momentum; Adam's beta1)")

    # --- topology (section 2.2) ---
    conv_channels: tuple[int, int, int] = (8, 16, 16)
    conv_kernels: tuple[int, int, int] = (8, 3, 3)
    conv_strides: tuple[int, int, int] = (8, 1, 1)
    pool_sizes: tuple[int, int, int] | Literal["auto"] = Field(
        (2, 2, 2), description="max-pool sizes, or 'auto': chosen from the image so the final map is ~8 x 8")
    conv_activation: Literal["relu", "linear"] = "relu"
    gru_units: int | None = Field(None, ge=1, description="None: 10 K")
    dense_units: int | None = Field(None, ge=1, description="None: 6 K")
    zero_init_output: bool = Field(True, description="output layer starts at zero, so u_0 = 0 (section 2.3)")
    init: Literal["torch", "keras"] = Field(
        "torch", description="initial weights: PyTorch's defaults, or Keras' (glorot kernels, orthogonal "
        "recurrent kernel, zero biases: the paper's TensorFlow 1.14)")
    output_init_gain: float = Field(1.0, ge=0, description="scale of the random output layer (zero_init_output off)")
    input_scaling: Literal["raw", "scaled"] = Field(
        "raw", description="J and u_{t-1} into the GRU as they are, or scaled: J' = 2 J - 1, "
        "u' = u / control_input_scale")
    control_input_scale: float = Field(1.0, gt=0, description="divisor of u_{t-1} (and w) with input_scaling scaled")
    feedback: Literal["output", "applied"] = Field(
        "output", description="u_{t-1} fed back: the network's own output, or the control the rig applied "
        "(clamped to its limits, read from the frame)")
    output_bound: float | None = Field(
        None, gt=0, description="U = b tanh(U / b) in controller coordinates (None: unbounded)")
    output: Literal["absolute", "increment"] = Field(
        "absolute", description="U = dense output (section 2.2) or u_{t-1} + dense output"
    )
    increment_leak: float = Field(
        0.0, ge=0, lt=1, description="increment output: U = (1 - leak) u_{t-1} + dense output, a pull towards "
        "x = 0 (the offset) that bounds the drift of modes the image does not show")
    feature_norm_steps: int = Field(
        0, ge=0, description="horizon of the running CNN-feature standardization (0: off); see network.py"
    )
    head_norm_steps: int = Field(0, ge=0, description="horizon of the running standardization before the output layer")
    output_bias: bool = Field(True, description="the linear output layer has a bias")
    control_input: bool = Field(True, description="the GRU sees u_{t-1} (and w) (section 2.2)")
    metric_input: bool = Field(True, description="the GRU sees J_t (section 2.2)")
    update_gate_bias: float | None = Field(None, description="initial GRU update-gate bias (None: PyTorch's init)")
    image_norm: Literal["peak", "none"] = Field("peak", description="divide each image by its maximum, or not")

    # --- diagnostics (controller.ai.diagnostics) ---
    diagnostics_every: int = Field(
        0, ge=0, description="steps between diagnostic samples (image sensitivity, image share, dead features, "
        "bias share); 0: off. They never change the run's commands.")

    # --- execution ---
    device: str = "cpu"
    threads: int | None = Field(None, ge=1, description="torch.set_num_threads at reset (None: leave as is)")
    seed: int = Field(0, ge=0)

    @model_validator(mode="before")
    @classmethod
    def _apply_presets(cls, values: Any) -> Any:
        if not isinstance(values, dict):
            return values
        values = dict(values)
        for field, presets in (("strategy", STRATEGY_PRESETS), ("topology", TOPOLOGY_PRESETS)):
            name = values.get(field, cls.model_fields[field].default)
            for key, value in presets.get(name, {}).items():
                values.setdefault(key, value)
        return values

    @model_validator(mode="after")
    def _consistent(self) -> AIConfig:
        if self.normalize_by == "a_sigma" and self.a_sigma == 0:
            raise ValueError("a_sigma = 0 with normalize_by = a_sigma divides by zero; use normalize_by = sigma_t")
        if self.normalize_by == "sigma_t" and self.a_sigma == 0 and self.b_sigma == 0:
            raise ValueError("a_sigma = b_sigma = 0 gives no perturbations to learn from")
        pools = () if self.pool_sizes == "auto" else self.pool_sizes
        if min(self.conv_channels + self.conv_kernels + self.conv_strides + pools) < 1:
            raise ValueError("convolution channels, kernels, strides and pools must be >= 1")
        if self.probe_basis == "zernike" and self.space != "channels":
            raise ValueError("probe_basis = zernike applies to the channels space (Zernike space already probes modes)")
        if self.probe_basis == "zernike" and self.algorithm == "ai_spgd":
            raise ValueError("probe_basis = zernike with ai_spgd: the SPGD part draws the probes (SPGD's space)")
        if self.algorithm == "gradient" and self.output != "absolute":
            raise ValueError("the gradient learner's output is the gradient itself: output must be absolute")
        if self.algorithm == "gradient" and self.probe_basis == "zernike":
            raise ValueError("probe_basis = zernike with the gradient learner: its step assumes per-coordinate probes")
        if self.gradient_basis == "zernike" and (self.algorithm != "gradient" or self.space != "channels"):
            raise ValueError("gradient_basis = zernike is the gradient learner's, on the channels space")
        if isinstance(self.loop_gain_bound, float | int) and self.loop_gain_bound <= 0:
            raise ValueError(f"loop_gain_bound must be > 0, 'auto' or 'off', got {self.loop_gain_bound}")
        if self.loop_gain_bound not in ("auto", "off") and self.algorithm in ("one_step", "ai_spgd"):
            raise ValueError(f"loop_gain_bound applies to two_step and gradient, not {self.algorithm}")
        if self.update_every is not None and self.update_every > self.window:
            raise ValueError(f"update_every = {self.update_every} exceeds the window N_ws = {self.window}")
        return self

    def effective_loop_gain_bound(self) -> float | None:
        """The inference loop-gain bound in force (``loop_gain_bound`` resolved; None: none)."""
        if self.loop_gain_bound == "off":
            return None
        if self.loop_gain_bound == "auto":
            return 1.0 if self.algorithm == "gradient" else None
        return float(self.loop_gain_bound)

    def gru_width(self, outputs: int) -> int:
        """GRU units: ``gru_units`` or 10 K (section 2.2)."""
        return self.gru_units or 10 * outputs

    def dense_width(self, outputs: int) -> int:
        """Dense units: ``dense_units`` or 6 K (section 2.2)."""
        return self.dense_units or 6 * outputs


_TRACKING_NETWORK: dict[str, Any] = dict(
    # Tuned on the circular tracking rig (section 3.1) with the two-step algorithm; see
    # controller/ai/README.md for the experiments behind each choice.
    output="increment",
    output_bias=False,
    control_input=False,
    metric_input=False,
    feature_norm_steps=500,
    head_norm_steps=3000,
    gru_units=64,
    dense_units=64,
    update_gate_bias=-3.0,
    conv_kernels=(9, 3, 3),
    conv_strides=(4, 1, 1),
    pool_sizes=(4, 4, 2),
    a_sigma=0.1,
    b_sigma=0.05,
    a_gamma=0.0,
    b_gamma=1.0,
    smoothness_gain=0.05,
)

LITERAL_NETWORK: dict[str, Any] = dict(
    # The network of section 2.2 as written: absolute output with bias, J and u_{t-1} into the GRU,
    # raw max-pooled features, PyTorch's initialization, a zero output layer.
    topology="paper", output="absolute", output_bias=True, control_input=True, metric_input=True,
    feature_norm_steps=0, head_norm_steps=0, update_gate_bias=None,
)

BEAM_IMAGE: dict[str, Any] = dict(
    # Chosen on the fast beam (seeds >= 100, one change at a time; docs/results.md, "Ablation") so the
    # output depends on the image (controller/ai/README.md explains each):
    topology="spatial",            # 8 x 8 x 15 features instead of a global max-pool's 1 x 1 x 16
    conv_activation="linear",      # as the authors' code: ReLU convolutions left 130-200 of 960 features dead
    init="keras",                  # glorot kernels, orthogonal recurrent kernel, zero biases
    zero_init_output=False,        # a random output layer (x 0.1): hidden layers get a gradient from the start
    output_init_gain=0.1,
    offset="focus",                # x = 0 is the focused beam: no output has to carry the -3.8 rad defocus
    input_scaling="scaled",        # J' = 2J - 1 and u_{t-1} / 1 into the GRU
    feedback="applied",            # u_{t-1} is the control the rig applied (clamped), read from the frame
    output_bound=3.0,              # U = 3 tanh(U / 3): every beamlet stays on the PVA
    feature_norm_steps=500,        # running centring/scaling of the CNN features
    optimizer="adam",              # the authors' code: Adam, 1e-4 (soft)
    a_sigma=0.08,                  # perturbations near dJ ~ 0.01 (1 - J) (section 2.1): 2-3x it, not 12x
    b_sigma=0.01,
    l2_gain=0.0,                   # with Adam, gamma_L = 1e-3 in the gradient outweighs the SPGD term
)

SCENARIO_DEFAULTS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    "tracking": {
        "image": {
            "soft": dict(_TRACKING_NETWORK, learning_rate=1e-4),
            "aggressive": dict(_TRACKING_NETWORK, learning_rate=1e-2),
        },
        "paper-literal": {"soft": dict(LITERAL_NETWORK), "aggressive": dict(LITERAL_NETWORK)},
    },
    "beam": {
        "image": {
            "soft": dict(BEAM_IMAGE, learning_rate=1e-4),
            "aggressive": dict(BEAM_IMAGE, learning_rate=1e-3, mu=0.5),
        },
        # What the beam experiments ran before the image conditioning (docs/results.md, "paper-literal"):
        # SPGD's beam perturbation schedule on the section 2.2 network.
        "paper-literal": {
            "soft": dict(LITERAL_NETWORK, a_sigma=0.3, b_sigma=0.05),
            "aggressive": dict(LITERAL_NETWORK, a_sigma=0.3, b_sigma=0.05),
        },
    },
}
"""Per-scenario defaults ``[scenario][conditioning][strategy]`` (keyed by ``RigDescription.scenario``),
applied by the factory over the strategy and topology presets."""
