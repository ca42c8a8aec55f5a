"""The self-learning AI controller (paper sections 1.4, 2.2-2.6) behind the ``ai*`` controller names.

:class:`AIController` composes the control space (channels or Zernike, section 2.6),
an SPGD object for the perturbation and gain schedules (section 2.1; in the combined
mode also for w, section 2.4), the :class:`~controller.ai.learner.Learner` (network,
replicas, window, optimizer) and one of the algorithms of controller.ai.algorithms.

Training switches off after ``train_exchanges`` command/frame exchanges (at the
next step boundary, so a pending probe is still answered) or by :meth:`set_training`;
``phase`` is ``train`` while a training step is in progress or training is on,
``inference`` otherwise. :meth:`reset` starts a new run (zero state, empty window,
training per the config) and keeps the learned weights when the rig has the same
shape; a new controller object starts from the seed's initial weights.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from controller.ai.algorithms import ALGORITHMS
from controller.ai.config import AIConfig, auto_pools
from controller.ai.diagnostics import Diagnostics
from controller.ai.learner import Learner
from controller.ai.loopgain import LoopGainBound
from controller.ai.network import TopologySpec, describe_topology, parameter_count
from controller.ai.regression import GradientFit
from controller.ai.replay import ProbeReplay
from controller.base import Action, Controller
from controller.perturbation import PerturbationSchedule, perturbation_rng
from controller.space import ControlSpace
from controller.spgd import SPGD, SPGDConfig
from controller.zernike import GeometryError, mode_count
from protocol.messages import Frame, RigDescription

SAVE_FORMAT = "powerbeam-ai-1"


def _spec_dict(spec: dict) -> dict:
    """A topology as plain JSON-like values (tuples as lists), for saving and comparing."""
    return {k: list(v) if isinstance(v, tuple | list) else v for k, v in spec.items()}


def topology_for(config: AIConfig, description: RigDescription, space: ControlSpace) -> TopologySpec:
    """The network widths of section 2.2 for a rig: K outputs in the controller's space, 10K / 6K by default
    (K counts the Q probe modes with ``probe_basis = "zernike"``: what the network can learn)."""
    d = space.dimension
    modal = config.probe_basis == "zernike" or config.gradient_basis == "zernike"
    learnable = mode_count(config.zernike_order) if modal else d
    extra = 1 + d + (d if config.algorithm == "ai_spgd" else 0)
    shape = description.image_shape
    pools = auto_pools(min(shape)) if config.pool_sizes == "auto" else tuple(config.pool_sizes)
    scaled = config.input_scaling == "scaled"
    return TopologySpec(
        image_shape=shape,
        num_outputs=learnable if config.gradient_basis == "zernike" else d,
        num_extra_inputs=extra,
        conv_channels=tuple(config.conv_channels),
        conv_kernels=tuple(config.conv_kernels),
        conv_strides=tuple(config.conv_strides),
        pool_sizes=pools,
        gru_units=config.gru_width(learnable),
        dense_units=config.dense_width(learnable),
        output=config.output,
        feature_norm_steps=config.feature_norm_steps,
        head_norm_steps=config.head_norm_steps,
        output_bias=config.output_bias,
        control_input=config.control_input,
        metric_input=config.metric_input,
        update_gate_bias=config.update_gate_bias,
        conv_activation=config.conv_activation,
        metric_scaling=(0.5, 0.5) if scaled else (0.0, 1.0),
        control_scaling=config.control_input_scale if scaled else 1.0,
        output_bound=config.output_bound,
        increment_leak=config.increment_leak,
    )


class AIController(Controller):
    """Self-learning AI controller: two-step (ts), one-step (os), combined SPGD + AI (section 2.4), or the
    probe-regression learner (``gradient``, controller.ai.gradient; beyond the paper)."""

    learns = True

    name = "ai"

    def __init__(self, config: AIConfig | None = None) -> None:
        super().__init__()
        self.config = config or AIConfig()
        self.learner: Learner | None = None
        self._learner_key: tuple | None = None
        self._loaded: tuple[dict, dict] | None = None
        self._training = self.config.train_exchanges != 0
        self.step_training = False
        self.exchanges = 0

    # --- set-up -------------------------------------------------------------------------

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        c = self.config
        if c.threads is not None:
            torch.set_num_threads(c.threads)
        self.space = ControlSpace(description, c.space, c.channel_scale, c.zernike_order, c.tilt_scaling, c.offset)
        spec = topology_for(c, description, self.space)
        key = (spec, c.device, c.window, c.update_every, c.optimizer, c.learning_rate, c.a_learning_rate, c.momentum,
               c.smoothness_gain, c.l2_gain, c.image_norm, c.credit, c.init, c.zero_init_output, c.output_init_gain)
        if self.learner is None or self.learner.spec != spec:
            from controller.settings import ControllerConfigError

            try:
                self.learner = self._build_learner(spec)
            except ValueError as exc:  # a topology that does not fit this rig's image: a settings error
                raise ControllerConfigError(f"{self.name}: {exc}") from None
        elif key != self._learner_key:
            # Same topology, new training settings: keep the learned weights, rebuild the rest.
            self.learner = self._build_learner(spec, self.learner.network)
        self._learner_key = key
        self.learner.reset_state()
        self.learner.updates = 0
        # The shared schedule of section 2.1 (controller.perturbation) draws the perturbations and gives the
        # network's update weight gamma (gain()). The combined mode (section 2.4) runs SPGD on w instead, with
        # SPGD's own gain schedule; its draws are then the perturbations the network learns from.
        self.perturbations = PerturbationSchedule(
            a_sigma=c.a_sigma, b_sigma=c.b_sigma, mu=c.mu, a_gamma=c.a_gamma, b_gamma=c.b_gamma,
            distribution=c.perturbation, dimension=self.space.dimension, rng=perturbation_rng(c.seed),
            basis=self._probe_basis(description))
        self.spgd: SPGD | None = None
        if c.algorithm == "ai_spgd":
            a_gamma, b_gamma = self.spgd_gains(description)
            self.spgd = SPGD(SPGDConfig(a_sigma=c.a_sigma, b_sigma=c.b_sigma, mu=c.mu, a_gamma=a_gamma,
                                        b_gamma=b_gamma, perturbation=c.perturbation, seed=c.seed))
            self.spgd.reset(self.space.description)
        self.diagnostics: Diagnostics | None = None
        self.learner.diagnostics = None
        self.replay: ProbeReplay | None = None
        self.fit: GradientFit | None = None
        self.gradient_map: np.ndarray | None = None
        """(D, Q): the fitted modal gradient G (Q) as the channel gradient P G (``gradient_basis = "zernike"``)."""
        if c.algorithm == "gradient":
            if c.gradient_basis == "zernike":
                # P = pinv(M), M the (Q, D) modes on the channels: du's mode coefficients are du P, and
                # dJ = G . (du P) = (P G) . du.
                self.gradient_map = np.linalg.pinv(self._mode_map(description, "gradient_basis"))
            self._build_fit(spec)
        if c.diagnostics_every > 0:
            self.diagnostics = Diagnostics(self.learner.network, self.space, description, c.diagnostics_every,
                                           output_map=None if self.gradient_map is None else self.gradient_map.T)
            self.learner.diagnostics = self.diagnostics
            self.learner.measure_every = max(1, c.diagnostics_every // (c.update_every or c.window))
        self.loop_bound: LoopGainBound | None = None
        bound = c.effective_loop_gain_bound()
        if bound is not None:
            try:
                self.loop_bound = LoopGainBound(self.learner.network, self.space, description, bound,
                                                c.loop_gain_every)
            except ValueError as exc:
                from controller.settings import ControllerConfigError

                raise ControllerConfigError(f"{self.name}: {exc}") from None
        self.algorithm = ALGORITHMS[c.algorithm](self)
        self._training = c.train_exchanges != 0
        self._resumed = False
        self.step_training = False
        self.exchanges = 0

    def _build_fit(self, spec: TopologySpec) -> None:
        """The probe replay and the least-squares fit of the ``gradient`` algorithm (controller.ai.gradient), built
        at every reset: a new run starts with an empty replay and a fresh optimizer state (the weights are kept)."""
        c = self.config
        learner = self.learner
        self.replay = ProbeReplay(c.replay_capacity, spec.image_shape, spec.num_extra_inputs, spec.num_outputs,
                                  spec.gru_units, learner.device, learner.dtype, seed=c.seed)
        probe_scale = c.a_sigma + c.b_sigma
        if self.gradient_map is not None:
            # A mode coefficient of a channel probe has the spread sigma ||P[:, m]|| / sqrt(3).
            probe_scale *= float(np.sqrt(np.mean(np.sum(self.gradient_map**2, axis=0))))
        self.fit = GradientFit(learner.network, self.replay, batch=c.replay_batch, passes=c.replay_passes,
                               warmup=c.replay_warmup, optimizer=c.optimizer, learning_rate=c.learning_rate,
                               momentum=c.momentum, l2_gain=c.l2_gain, probe_scale=probe_scale)

    def loop_gain(self, step_of) -> float:
        """kappa of this inference step (controller.ai.loopgain; 1 without a bound), measured on the loaded
        inputs before the inference that uses them; ``step_of`` maps outputs (B, K) to unscaled steps."""
        if self.loop_bound is None:
            return 1.0
        learner = self.learner
        return self.loop_bound.update(learner.image, learner.extra, learner.inference.state, step_of)

    def perturbation_tensor(self, du: np.ndarray) -> torch.Tensor:
        """du on the learner's device (its mode coefficients du P with ``gradient_basis = "zernike"``), in the
        learner's preallocated buffer (overwritten by the next call)."""
        return self.learner.perturbation(du if self.gradient_map is None else du @ self.gradient_map)

    def channel_gradient(self, outputs: np.ndarray) -> np.ndarray:
        """The network's outputs (..., K_out) as steps of the control coordinates (..., D): themselves, or P o."""
        return outputs if self.gradient_map is None else outputs @ self.gradient_map.T

    def _probe_basis(self, description: RigDescription) -> np.ndarray | None:
        """Modal probes on the channels (``probe_basis = "zernike"``): the Zernike modes R (section 2.6) in the
        channel coordinates x = (u - u_0) / s, one row per mode, so xi = 1 is 1 rad RMS of that mode."""
        return self._mode_map(description, "probe_basis") if self.config.probe_basis == "zernike" else None

    def _mode_map(self, description: RigDescription, setting: str) -> np.ndarray:
        c = self.config
        try:
            return self.space.mode_map(description, c.zernike_order, c.tilt_scaling)
        except GeometryError as exc:
            from controller.settings import ControllerConfigError

            raise ControllerConfigError(f"{self.name}: {setting} = zernike: {exc}") from None

    def spgd_gains(self, description: RigDescription) -> tuple[float, float]:
        """(a_gamma, b_gamma) of the SPGD the combined mode runs on w and the gradient learner runs while it trains:
        the settings spgd_a_gamma / spgd_b_gamma, else SPGD's defaults for the rig and space."""
        from controller.spgd import SCENARIO_DEFAULTS, ZERNIKE_DEFAULTS, SPGDConfig

        c = self.config
        table = ZERNIKE_DEFAULTS if c.space == "zernike" else SCENARIO_DEFAULTS
        defaults = {**SPGDConfig().model_dump(), **table.get(description.scenario, {})}
        return (c.spgd_a_gamma if c.spgd_a_gamma is not None else defaults["a_gamma"],
                c.spgd_b_gamma if c.spgd_b_gamma is not None else defaults["b_gamma"])

    def gain(self, metric: float) -> float:
        """gamma_t = a_gamma (1 - J_t) + b_gamma of eqs. (ts), (os): the network's update weight."""
        return self.perturbations.gain(metric)

    def _build_learner(self, spec: TopologySpec, network=None) -> Learner:
        c = self.config
        learner = Learner(
            spec,
            seed=c.seed,
            device=c.device,
            window=c.window,
            update_every=c.update_every or c.window,
            optimizer=c.optimizer,
            learning_rate=c.learning_rate,
            momentum=c.momentum,
            smoothness_gain=c.smoothness_gain,
            l2_gain=c.l2_gain,
            image_norm=c.image_norm,
            zero_init_output=c.zero_init_output,
            init=c.init,
            output_init_gain=c.output_init_gain,
            credit=c.credit,
            network=network,
            a_learning_rate=c.a_learning_rate,
        )
        if self._loaded is not None:
            saved_spec, state = self._loaded
            wanted = _spec_dict(spec.__dict__)
            # Files saved before a topology field existed hold its default (the behaviour they were built with).
            defaults = {f.name: f.default for f in dataclasses.fields(TopologySpec)
                        if f.default is not dataclasses.MISSING}
            saved = _spec_dict({**defaults, **saved_spec})
            if saved != wanted:
                raise ValueError(f"the saved network was built for {saved}, this rig needs {wanted}")
            learner.network.load_state_dict(state)
            self._loaded = None
        return learner

    # --- the Controller interface -------------------------------------------------------------

    def start(self) -> Action:
        return self.algorithm.start()

    def step(self, frame: Frame) -> Action:
        self.exchanges += 1
        action = self.algorithm.step(frame)
        limit = self.config.train_exchanges
        if self._training and limit is not None and self.exchanges >= limit:
            self._training = False
        return action

    @property
    def phase(self) -> str:
        return "train" if self._training or self.step_training else "inference"

    @property
    def training(self) -> bool:
        """Whether new steps train (perturb and update the weights)."""
        return self._training

    def set_training(self, on: bool) -> None:
        """Switch training on or off from the next step on (a step in progress finishes as it began)."""
        if on and not self._training:
            self._resumed = True
        self._training = bool(on)

    # --- used by the algorithms -------------------------------------------------------------------

    def begin_step(self) -> bool:
        """Start a step; True if it trains."""
        if self._training and self._resumed:
            self.learner.restart_window()
            self._resumed = False
        self.step_training = self._training
        self.learner.inference.observing = self._training
        return self.step_training

    def end_step(self) -> None:
        self.step_training = False
        self.updates = self.learner.updates

    def infer(self, scale: float = 1.0):
        """The network's next output on the loaded inputs (diagnostics sampled first when due; ``scale``: the
        controller's step per unit of output, so their tilt-gain ratio is the step's)."""
        d = self.diagnostics
        if d is not None and d.due():
            learner = self.learner
            d.sample(learner.image, learner.extra, learner.inference.state, self.phase == "train", scale)
        return self.learner.infer()

    def applied(self, x):
        """Coordinates of the command the rig applies for x: clamped to its limits."""
        u = np.clip(self.space.to_rig(x), self.description.lower_limits, self.description.upper_limits)
        return self.space.from_rig(u)

    def update_weight(self, gamma: float, d_metric: float, sigma: float, metric: float = 0.0) -> float:
        """(gamma_t / a_sigma) dJ_t of eq. (ts)/(os), or (gamma_t / sigma_t) dJ_t of eq. (08)."""
        if self.diagnostics is not None:
            self.diagnostics.probe(metric, d_metric)
        c = self.config
        scale = c.a_sigma if c.normalize_by == "a_sigma" else sigma
        return gamma * d_metric / scale

    # --- reporting, persistence ------------------------------------------------------------------

    @property
    def perturbation_amplitude(self) -> float:
        """sigma of the last perturbation (SPGD's on w in the combined mode)."""
        if self.spgd is not None:
            return self.spgd.sigma
        return self.perturbations.sigma if hasattr(self, "perturbations") else 0.0

    def parameter_count(self) -> int:
        """P, the number of trainable weights (after :meth:`reset`)."""
        return parameter_count(self._network())

    def topology(self) -> dict:
        """Layer widths and parameter count (after :meth:`reset`)."""
        return describe_topology(self._network())

    def status(self) -> dict[str, float]:
        out = {
            "training": float(self._training),
            "updates": float(self.updates),
            "exchanges": float(self.exchanges),
            "sigma": float(self.perturbation_amplitude),
            # The optimizer's step of the last update (the configured one until a_learning_rate changes it).
            "learning_rate": float(self.config.learning_rate if self.learner is None
                                   else self.learner.last_learning_rate),
        }
        if self.learner is not None:
            out["parameters"] = float(parameter_count(self.learner.network))
            if self.learner.update.last_objective is not None:
                out["objective"] = float(self.learner.update.last_objective)
        if self.config.algorithm == "ai_spgd" and self.learner is not None:
            out["spgd_updates"] = float(self.spgd.updates)
        if getattr(self, "fit", None) is not None:
            out["replay_probes"] = float(self.replay.count)
            if self.fit.last_loss is not None:
                out["fit_loss"] = float(self.fit.last_loss)
        if getattr(self, "loop_bound", None) is not None:
            out["loop_gain_kappa"] = float(self.loop_bound.kappa)
        if getattr(self, "diagnostics", None) is not None:
            out.update(self.diagnostics.latest())
        return out

    def diagnostics_report(self) -> dict | None:
        """The run's diagnostics (controller.ai.diagnostics: summary and series), None when off."""
        d = getattr(self, "diagnostics", None)
        if d is None:
            return None
        report = d.report()
        if getattr(self, "loop_bound", None) is not None:
            report["summary"]["loop_gain"] = self.loop_bound.report()
        return report

    def _network(self):
        if self.learner is None:
            raise RuntimeError("the network is built at reset(description): reset the controller first")
        return self.learner.network

    def save(self, path: str | Path) -> None:
        """One file with the network's state dict, its topology and the config that made it."""
        network = self._network()
        spec = _spec_dict(self.learner.spec.__dict__)
        torch.save(
            {
                "format": SAVE_FORMAT,
                "config": self.config.model_dump(mode="json"),
                "spec": spec,
                "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
            },
            Path(path),
        )

    @staticmethod
    def _read(path: str | Path) -> dict:
        try:
            data = torch.load(Path(path), map_location="cpu", weights_only=True)
        except Exception:  # torch's own message suggests unsafe loading; the file is simply not ours
            raise ValueError(f"{path} is not a saved AI controller (torch cannot read it)") from None
        if not isinstance(data, dict) or data.get("format") != SAVE_FORMAT:
            raise ValueError(f"{path} is not a saved AI controller ({SAVE_FORMAT})")
        return data

    @classmethod
    def load(cls, path: str | Path, **overrides) -> AIController:
        """A controller with the saved config (``overrides`` replace settings, e.g. ``device``) and weights.

        The weights are loaded at :meth:`reset`, which checks that the rig gives the same topology.
        """
        data = cls._read(path)
        controller = cls(AIConfig.model_validate({**data["config"], **overrides}))
        controller._loaded = (data["spec"], data["state_dict"])
        return controller

    def load_weights(self, path: str | Path) -> None:
        """Take a saved network's weights (and running statistics) with this controller's own settings: they
        replace the weights at the next :meth:`reset`, which checks that the topology is the same."""
        data = self._read(path)
        self._loaded = (data["spec"], data["state_dict"])
        self.learner = None  # rebuilt at reset, from the loaded weights
