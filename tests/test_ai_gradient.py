"""The probe-regression learner (``ai-gradient``; issue 33): replay, least-squares fit, loop-gain bound.

- On a synthetic smooth plant whose image shows the residual r (a spot displaced by r) and whose
  metric is J = 1 - a |r|^2, the fit of dJ ~ G . du over replayed minibatches recovers the true
  gradient -2 a r from the image on held-out states (correlation >= 0.9), and replaying a converged
  fit leaves it where it is. Probes whose increments are paired with the wrong perturbation teach
  nothing (the measure discriminates).
- The loop-gain bound scales the inference step of a law with a known tilt response to the bound.
- While it trains, the learner's commands are SPGD's (same seed, gains, amplitudes, start).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from controller.ai.loopgain import LoopGainBound
from controller.ai.network import TopologySpec, build_network
from controller.ai.regression import GradientFit
from controller.ai.replay import ProbeReplay, ReplayError
from controller.registry import build_controller
from controller.settings import ControllerConfigError
from controller.space import ControlSpace
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol.messages import FrameFlag, ImageSpec
from tests.helpers import hex_description
from tests.test_ai_image import CentroidLaw, spot

SIDE = 16
CURVATURE = 0.1
"""a of J = 1 - a |r|^2: grad J = -2 a r."""
SIGMA = 0.1
"""Probe amplitude of the synthetic plant (uniform in [-sigma, sigma] per coordinate)."""
RECOVERY_FLOOR = 0.9
"""Correlation of the fitted G with the true gradient on held-out states (the issue's goal; measured 0.98)."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Controls x and residuals r = x - x* of n states (x* random, so only the image tells r)."""
    r = rng.uniform(-1.0, 1.0, (n, 2))
    x = rng.uniform(-1.0, 1.0, (n, 2))
    return x, r


def _image(r: np.ndarray) -> torch.Tensor:
    c = (SIDE - 1) / 2
    return torch.from_numpy(spot(c + 3.0 * r[0], c + 3.0 * r[1], n=SIDE))


def _metric(r: np.ndarray) -> float:
    return float(1.0 - CURVATURE * np.dot(r, r))


def _extra(metric: float, x: np.ndarray) -> torch.Tensor:
    return torch.tensor([metric, *x], dtype=torch.float32)


def _network(seed: int = 3):
    spec = TopologySpec(image_shape=(SIDE, SIDE), num_outputs=2, num_extra_inputs=3, conv_channels=(4, 4, 4),
                        conv_kernels=(3, 3, 3), conv_strides=(1, 1, 1), pool_sizes=(2, 2, 2), gru_units=32,
                        dense_units=32)
    return build_network(spec, seed, zero_init_output=False, init="keras", output_gain=0.1)


def _fill(replay: ProbeReplay, rng: np.random.Generator, n: int, pairing: str = "right") -> None:
    """n probes of the synthetic plant; ``pairing="wrong"`` commits each dJ with the next probe's du."""
    x, r = _states(rng, n)
    du = rng.uniform(-SIGMA, SIGMA, (n, 2))
    increments = [_metric(r[i] + du[i]) - _metric(r[i]) for i in range(n)]
    state = torch.zeros(32)
    for i in range(n):
        j = (i + 1) % n if pairing == "wrong" else i
        replay.stage(_image(r[i]), _extra(_metric(r[i]), x[i]), state, torch.tensor(du[j], dtype=torch.float32))
        replay.commit(increments[i])


def _fitted(pairing: str = "right", updates: int = 1500) -> tuple[GradientFit, np.random.Generator]:
    network = _network()
    replay = ProbeReplay(2048, (SIDE, SIDE), 3, 2, 32, torch.device("cpu"), seed=5)
    rng = np.random.default_rng(11)
    _fill(replay, rng, 1024, pairing)
    fit = GradientFit(network, replay, batch=32, passes=1, warmup=32, optimizer="adam", learning_rate=3e-3,
                      momentum=0.9, l2_gain=0.0, probe_scale=SIGMA)
    for _ in range(updates):
        assert fit.update()
    return fit, rng


def _held_out(fit: GradientFit, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(fitted G, true gradient) on 200 fresh states."""
    x, r = _states(rng, 200)
    images = torch.stack([_image(ri)[None] for ri in r])
    extra = torch.stack([_extra(_metric(ri), xi) for xi, ri in zip(x, r, strict=True)])
    with torch.no_grad():
        g = fit.network.steps(images, extra, torch.zeros(200, 32)).double().numpy() * fit.output_scale
    return g, -2.0 * CURVATURE * r


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


@pytest.fixture(scope="module")
def converged():
    return _fitted()


def test_the_fit_recovers_the_gradient_from_the_image(converged) -> None:
    fit, rng = converged
    g, truth = _held_out(fit, np.random.default_rng(21))
    assert _correlation(g, truth) >= RECOVERY_FLOOR
    # The fitted G has the gradient's size, not only its direction (least squares is unbiased).
    assert np.linalg.norm(g) / np.linalg.norm(truth) == pytest.approx(1.0, abs=0.2)


def test_replaying_a_converged_fit_leaves_it_unchanged(converged) -> None:
    """The target is a measurement: a G that matches the probes gets no push from seeing them again."""
    fit, _ = converged
    before, truth = _held_out(fit, np.random.default_rng(22))
    for _ in range(300):
        fit.update()  # no new probes: the same 1024, replayed
    after, _ = _held_out(fit, np.random.default_rng(22))
    assert np.linalg.norm(after - before) / np.linalg.norm(before) < 0.15
    assert _correlation(after, truth) >= RECOVERY_FLOOR


def test_increments_paired_with_the_wrong_probe_teach_nothing() -> None:
    fit, _ = _fitted("wrong", updates=600)
    g, truth = _held_out(fit, np.random.default_rng(21))
    assert abs(_correlation(g, truth)) < 0.5


def test_the_replay_buffer_rings_and_refuses_what_it_cannot_hold() -> None:
    replay = ProbeReplay(3, (2, 2), 2, 1, 1, torch.device("cpu"))
    with pytest.raises(ReplayError):
        replay.commit(0.1)  # nothing staged
    with pytest.raises(ReplayError):
        replay.sample(4)  # nothing committed
    for i in range(5):
        replay.stage(torch.full((2, 2), float(i)), torch.zeros(2), torch.zeros(1), torch.tensor([float(i)]))
        replay.commit(10.0 + i)
    assert replay.count == 3 and replay.stored == 5
    # Probes 2, 3, 4 remain (0 and 1 overwritten), each increment with its own inputs.
    kept = sorted(zip(replay.perturbations[:, 0].tolist(), replay.increments.tolist(), strict=True))
    assert kept == [(2.0, 12.0), (3.0, 13.0), (4.0, 14.0)]
    assert set(replay.sample(64).tolist()) <= {0, 1, 2}
    replay.stage(torch.zeros(2, 2), torch.zeros(2), torch.zeros(1), torch.zeros(1))
    replay.discard()
    with pytest.raises(ReplayError):
        replay.commit(0.0)


def _space():
    from dataclasses import replace

    desc = replace(hex_description(), image=ImageSpec(32, 32, 0.003125, -0.05, -0.05))
    return desc, ControlSpace(desc, "zernike", offset="focus")


@pytest.mark.parametrize("law_gain, kappa", [(3.0, 1 / 3), (-3.0, 1 / 3), (0.5, 1.0)])
def test_the_loop_gain_bound_scales_a_known_law_to_the_bound(law_gain: float, kappa: float) -> None:
    desc, space = _space()
    law = CentroidLaw(space.dimension, law_gain, space.rig_tilt_gain(desc))
    bound = LoopGainBound(law, space, desc, bound=1.0, every=2)
    image = torch.from_numpy(spot(16.5, 14.0))[None, None]
    extra = torch.zeros(1, 1 + space.dimension)
    got = [bound.update(image, extra, torch.zeros(1, 1, 4), lambda outputs: outputs) for _ in range(3)]
    assert got == pytest.approx([kappa] * 3, rel=0.02)
    report = bound.report()
    assert report["loop_gain_measurements"] == 2  # every 2nd step, held in between
    assert report["loop_gain_max_ratio"] == pytest.approx(abs(law_gain), rel=0.02)
    assert report["loop_gain_max_applied"] == pytest.approx(min(abs(law_gain), 1.0), rel=0.02)
    # The step's own scale counts: the same law at a tenth of the step is within the bound.
    small = LoopGainBound(law, space, desc, bound=1.0, every=1)
    assert small.update(image, extra, torch.zeros(1, 1, 4), lambda outputs: 0.1 * outputs) == 1.0


def _fast_beam(seed: int):
    return make_rig("beam", preset="fast", rig_name="beam", seed=seed, overrides=dict(
        screens="infinite", wind_speed_m_s=4.0, cn2=1e-15, fft_threads=1))


GRADIENT_SETTINGS = dict(space="channels", channel_scale="aperture", a_sigma=0.2, b_sigma=0.03,
                         gru_units=32, dense_units=32, replay_warmup=16, replay_every=4)


def test_while_it_trains_the_learner_commands_what_spgd_commands() -> None:
    """Training is SPGD (section 2.1) with SPGD's beam gains: the same seed gives the same commands."""
    steps = 60
    rig = _fast_beam(5)
    ai = build_controller("ai-gradient", rig.describe(), dict(GRADIENT_SETTINGS), seed=5)
    ours: list[np.ndarray] = []
    run_inprocess(rig, ai, 2 * steps, on_frame=lambda f, c: ours.append(c.control.copy()))
    rig = _fast_beam(5)
    spgd = build_controller("spgd", rig.describe(), dict(a_sigma=0.2, b_sigma=0.03, offset="focus"), seed=5)
    theirs: list[np.ndarray] = []
    run_inprocess(rig, spgd, 2 * steps, on_frame=lambda f, c: theirs.append(c.control.copy()))
    assert ai.status()["replay_probes"] == steps and ai.status()["updates"] > 0
    np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=0, atol=1e-9)


def _inference_run(bound: float, train: int = 40, infer: int = 30):
    rig = _fast_beam(6)
    ctl = build_controller("ai-gradient", rig.describe(), dict(
        GRADIENT_SETTINGS, train_exchanges=2 * train, loop_gain_bound=bound, loop_gain_every=1,
        diagnostics_every=5), seed=6)
    frames = []
    run_inprocess(rig, ctl, 2 * train + infer, on_frame=lambda f, c: frames.append((f.flags, c.control.copy())))
    return ctl, frames[2 * train - 1:]


def test_in_inference_it_steps_without_probes_within_its_loop_gain() -> None:
    free, free_frames = _inference_run(1e6)
    ctl, frames = _inference_run(1e-6)
    assert not any(flags & FrameFlag.PROBE for flags, _ in frames[1:])
    report = ctl.diagnostics_report()["summary"]
    loop = report["loop_gain"]
    assert loop["loop_gain_measurements"] == len(frames) - 1
    assert loop["loop_gain_max_applied"] <= 1e-6 * (1 + 1e-9) < loop["loop_gain_max_ratio"]
    assert abs(report["inference"]["tilt_gain_ratio"]) <= 1e-6 * (1 + 1e-6)
    # The commands carry kappa: the first inference step (same inputs in both runs) is kappa times the free one.
    kappa = loop["loop_gain_mean_kappa"]
    assert kappa < 0.1 and free.diagnostics_report()["summary"]["loop_gain"]["loop_gain_mean_kappa"] == 1.0
    step = np.linalg.norm(frames[1][1] - frames[0][1])
    free_step = np.linalg.norm(free_frames[1][1] - free_frames[0][1])
    assert free_step > 0 and step / free_step < 0.1


def test_settings_the_learner_cannot_honour_are_refused() -> None:
    rig = _fast_beam(1)
    for bad in (dict(output="increment"), dict(probe_basis="zernike"), dict(loop_gain_bound=0.0)):
        with pytest.raises(ControllerConfigError):
            build_controller("ai-gradient", rig.describe(), {**GRADIENT_SETTINGS, **bad}, seed=1)
    with pytest.raises(ControllerConfigError):
        build_controller("ai-onestep", rig.describe(), dict(loop_gain_bound=1.0), seed=1)


def test_a_modal_gradient_steps_along_the_modes_only() -> None:
    """``gradient_basis = "zernike"``: G spans the Q = 14 modes; probes are stored as their mode coefficients
    du P and every inference step is P G, in the span of the modes (a channel piston outside it never moves)."""
    train, infer = 30, 20
    rig = _fast_beam(7)
    ctl = build_controller("ai-gradient", rig.describe(), dict(
        GRADIENT_SETTINGS, gradient_basis="zernike", train_exchanges=2 * train), seed=7)
    frames = []
    run_inprocess(rig, ctl, 2 * train + infer, on_frame=lambda f, c: frames.append(c.control.copy()))
    assert ctl.learner.spec.num_outputs == 14 and ctl.gradient_map.shape == (57, 14)
    modes = ctl.space.mode_map(rig.describe(), 4)
    np.testing.assert_allclose(ctl.gradient_map, np.linalg.pinv(modes))
    stored = ctl.replay.perturbations[: ctl.replay.count].double().numpy()
    assert stored.shape == (train, 14) and np.abs(stored).max() > 0
    steps = np.diff([ctl.space.from_rig(u) for u in frames[2 * train - 1:]], axis=0)
    assert np.abs(steps).max() > 0
    coefficients = np.linalg.lstsq(ctl.gradient_map, steps.T, rcond=None)[0]
    np.testing.assert_allclose(ctl.gradient_map @ coefficients, steps.T, atol=1e-9 * np.abs(steps).max())
    with pytest.raises(ControllerConfigError):
        build_controller("ai", rig.describe(), dict(gradient_basis="zernike"), seed=7)


def test_the_inference_leak_pulls_towards_the_focus() -> None:
    """``gradient_leak``: x_{t+1} = (1 - leak) x_t + step; with the step held near zero by a tiny loop-gain bound,
    each inference step shrinks the coordinates (x = 0 is the focus) by the leak."""
    train, infer, leak = 30, 10, 0.05
    rig = _fast_beam(8)
    ctl = build_controller("ai-gradient", rig.describe(), dict(
        GRADIENT_SETTINGS, train_exchanges=2 * train, gradient_leak=leak, loop_gain_bound=1e-12, loop_gain_every=1),
        seed=8)
    commands = []
    run_inprocess(rig, ctl, 2 * train + infer, on_frame=lambda f, c: commands.append(c.control.copy()))
    x = np.asarray([ctl.space.from_rig(u) for u in commands[2 * train - 1:]])
    assert np.abs(x[0]).max() > 0.1  # SPGD moved away from the focus while it trained
    np.testing.assert_allclose(x[1:], (1 - leak) * x[:-1], rtol=0, atol=1e-6 * np.abs(x).max())


def _oracle_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "gradient_oracle.py"
    spec = importlib.util.spec_from_file_location("gradient_oracle", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_oracle_gradient_predicts_measured_increments() -> None:
    """scripts/gradient_oracle.py's true gradient (central differences through the turbulence at one instant)
    against independent measurements: dJ of random small probes at that instant, J(x + du) - J(x) ~ g . du."""
    oracle = _oracle_module()
    rig = make_rig("beam", preset="fast", rig_name="beam", seed=3, overrides=oracle.FIGURE_10)
    rig.configure()
    space = ControlSpace(rig.describe(), "channels", "aperture", offset="focus")
    rng = np.random.default_rng(4)
    control = space.to_rig(rng.uniform(-0.5, 0.5, space.dimension))
    t = 0.01
    g = oracle.true_gradient(rig, space, control, t, h=0.01)
    probes = rng.uniform(-0.03, 0.03, (40, space.dimension))
    x = space.from_rig(control)
    j, _ = rig.measure_batch(np.array([space.to_rig(x + p) for p in [np.zeros_like(x), *probes]]), t)
    predicted, measured = probes @ g, j[1:] - j[0]
    assert _correlation(predicted, measured) > 0.95
    assert np.dot(predicted, measured) / np.dot(predicted, predicted) == pytest.approx(1.0, abs=0.15)  # its size
    lines: list[str] = []
    report = oracle.run(5, 20, 12, dict(gru_units=16, dense_units=16, replay_warmup=8, replay_every=4), 4,
                        say=lines.append)
    assert len(lines) == 3 and report["inference_steps"] == 12 and len(report["inference_quarters"]) == 4
    assert all(-1.0 <= json.loads(line)["corr"] <= 1.0 for line in lines)


def test_on_policy_training_adds_the_fitted_step_to_spgd_s() -> None:
    """``training_gradient_share = 1``: the same probes (two exchanges per step), but each step adds the network's
    gradient step to SPGD's, so the commands leave SPGD's."""
    steps = 40
    runs = {}
    for share in (0.0, 1.0):
        rig = _fast_beam(9)
        ctl = build_controller("ai-gradient", rig.describe(), dict(GRADIENT_SETTINGS, training_gradient_share=share),
                               seed=9)
        commands: list[np.ndarray] = []
        run_inprocess(rig, ctl, 2 * steps, on_frame=lambda f, c, out=commands: out.append(c.control.copy()))
        runs[share] = np.asarray(commands)
    assert ctl.status()["replay_probes"] == steps
    np.testing.assert_array_equal(runs[1.0][0], runs[0.0][0])  # the same start
    assert np.abs(runs[1.0][-1] - runs[0.0][-1]).max() > 1e-6
