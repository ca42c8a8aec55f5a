"""The self-learning AI controller (paper sections 2.2-2.6, 3.1): update rule, algorithms, behaviour, persistence."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.func import functional_call

from controller.ai import AIConfig, AIController, build_ai_controller
from controller.ai.bench import bench_description
from controller.ai.gru import gru_sequence
from controller.ai.learner import Learner
from controller.ai.network import TopologySpec, build_network, parameter_count
from controller.registry import ControllerConfigError
from controller.spgd import SCENARIO_DEFAULTS as SPGD_DEFAULTS
from controller.spgd import SPGD, SPGDConfig
from controller.zernike import focus_command
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol.messages import CommandKind
from tests.helpers import hex_description

SMALL_NET = dict(
    topology="compact", conv_channels=(2, 3, 2), conv_kernels=(3, 3, 3), conv_strides=(1, 1, 1),
    pool_sizes=(2, 2, 2), gru_units=5, dense_units=4,
)
"""A tiny network for 16 x 16 images: fast enough to run hundreds of updates in a test."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def frame(metric: float, image: np.ndarray) -> SimpleNamespace:
    """What a controller reads of a frame: the metric and the image."""
    return SimpleNamespace(metric=metric, image=image)


def tracking(name: str = "ai", overrides: dict | None = None, seed: int = 1, **plant):
    rig = make_rig("tracking", seed=seed, overrides=plant)
    return rig, build_ai_controller(name, rig.describe(), dict(overrides or {}), seed)


def commands(controller, rig, iterations: int) -> list:
    out = []
    run_inprocess(rig, controller, iterations, on_frame=lambda f, c: out.append(c))
    return out


# --- the update rule -----------------------------------------------------------------------------


def test_one_update_is_the_vector_jacobian_product_of_eq_ts() -> None:
    """alpha' - alpha = lr sum_tau sum_k (gamma / a_sigma) dJ du^k dU^k/dalpha, by an independent Jacobian."""
    k, steps, lr = 3, 3, 0.05
    spec = TopologySpec(
        image_shape=(16, 16), num_outputs=k, num_extra_inputs=1 + k, conv_channels=(2, 3, 2),
        conv_kernels=(3, 3, 3), conv_strides=(1, 1, 1), pool_sizes=(2, 2, 2), gru_units=5, dense_units=4,
    )
    learner = Learner(
        spec, seed=3, device="cpu", window=steps, update_every=10**9, optimizer="sgd", learning_rate=lr,
        momentum=0.0, smoothness_gain=0.0, l2_gain=0.0, zero_init_output=False, dtype=torch.float64,
    )
    rng = np.random.default_rng(0)
    for _ in range(steps):
        learner.load_image(rng.random((16, 16)))
        learner.set_extra(float(rng.random()), rng.normal(size=k))
        learner.record(rng.uniform(-0.1, 0.1, k), float(rng.normal()))
        learner.infer()
    images, extra, du, weights, h0 = (t.clone() for t in learner.window.ordered())
    net = learner.network
    names = [n for n, _ in net.named_parameters()]
    before = tuple(p.detach().clone() for p in net.parameters())

    def sub(params: dict, prefix: str) -> dict:
        return {n[len(prefix) :]: v for n, v in params.items() if n.startswith(prefix)}

    def outputs(*flat: torch.Tensor) -> torch.Tensor:
        # torch's own GRU, not the controller's window-batched one.
        params = dict(zip(names, flat, strict=True))
        features = functional_call(net.features, sub(params, "features."), (images,))
        sequence = torch.cat((features, extra), dim=1).unsqueeze(1)
        hidden, _ = functional_call(net.gru, sub(params, "gru."), (sequence, h0))
        head = functional_call(net.dense, sub(params, "dense."), (hidden.squeeze(1),))
        return functional_call(net.output, sub(params, "output."), (head,))

    jacobians = torch.autograd.functional.jacobian(outputs, before)
    coefficient = weights[:, None] * du  # (gamma / a_sigma) dJ du^k per step
    expected = torch.cat([lr * torch.einsum("nk,nk...->...", coefficient, j).flatten() for j in jacobians])
    learner.update(learner.window)
    change = torch.cat([(p.detach() - b).flatten() for p, b in zip(net.parameters(), before, strict=True)])
    assert torch.linalg.vector_norm(change - expected) <= 1e-6 * torch.linalg.vector_norm(expected)
    assert torch.linalg.vector_norm(expected) > 0


def test_metric_following_step_is_the_constant_step_at_the_windows_mean_metric() -> None:
    """a_learning_rate: the update equals a constant-step update of learning_rate + a (1 - mean J of the window).

    The two-step algorithm (ts) passes each step's J_t; the metrics differ per step, so a
    rate from the first or the last J alone fails this, and so does J_t not passed (J = 0).
    """
    desc = bench_description(3, (16, 16))
    base, slope, metrics = 0.02, 0.3, (0.2, 0.5, 0.9, 0.6)
    rate = base + slope * (1 - np.mean(metrics))  # 0.175; from the last J alone 0.14, the first 0.26
    image = np.random.default_rng(1).random((16, 16)).astype(np.float32)
    changes = []
    for settings in (dict(learning_rate=rate), dict(learning_rate=base, a_learning_rate=slope)):
        ctl = AIController(AIConfig(**SMALL_NET, optimizer="sgd", momentum=0.0, smoothness_gain=0.0, l2_gain=0.0,
                                    zero_init_output=False, a_sigma=0.1, b_sigma=0.01, seed=5, **settings))
        ctl.reset(desc)
        before = [p.detach().clone() for p in ctl.learner.network.parameters()]
        ctl.start()
        for j in metrics:  # APPLY answered with J_t, the probe with J_t + 0.01
            ctl.step(frame(j, image))
            ctl.step(frame(j + 0.01, image))
        assert ctl.updates == 1
        changes.append(torch.cat([(p.detach() - b).flatten()
                                  for p, b in zip(ctl.learner.network.parameters(), before, strict=True)]))
    assert ctl.status()["learning_rate"] == pytest.approx(rate)
    assert torch.linalg.vector_norm(changes[0]) > 0
    torch.testing.assert_close(changes[1], changes[0], rtol=1e-5, atol=1e-9)


def test_expected_update_follows_the_true_gradient_of_a_smooth_metric() -> None:
    """With J = exp(-|u - u*|^2), the mean weight change over many perturbations is along dJ(U(alpha))/dalpha."""
    desc = bench_description(3, (16, 16))
    ctl = AIController(AIConfig(
        **SMALL_NET, window=1, optimizer="sgd", learning_rate=1.0, smoothness_gain=0.0, l2_gain=0.0,
        zero_init_output=False, a_sigma=0.05, b_sigma=0.0, seed=2,
    ))
    ctl.reset(desc)
    learner, net = ctl.learner, ctl.learner.network
    image = np.random.default_rng(1).random((16, 16)).astype(np.float32)
    learner.load_image(image)
    learner.set_extra(0.5, np.zeros(3))
    with torch.no_grad():
        u0 = net(learner.image, learner.extra, net.initial_state())[0][0].double().numpy()
    target = u0 + np.array([0.3, -0.2, 0.1])

    def metric(u: np.ndarray) -> float:
        return float(np.exp(-np.sum((u - target) ** 2)))

    net.zero_grad()
    out = net(learner.image, learner.extra, net.initial_state())[0][0]
    grad_u = torch.from_numpy(-2 * (u0 - target) * metric(u0)).to(out.dtype)
    (out * grad_u).sum().backward()
    true_gradient = torch.cat([p.grad.flatten() for p in net.parameters()]).clone()
    before = [p.detach().clone() for p in net.parameters()]
    mean_change = torch.zeros_like(true_gradient)
    draws = 400
    for _ in range(draws):
        learner.reset_state()
        learner.load_image(image)
        learner.set_extra(0.5, np.zeros(3))
        sigma = ctl.perturbations.amplitude(metric(u0))
        du = ctl.perturbations.draw(sigma)
        weight = ctl.update_weight(ctl.perturbations.gain(metric(u0)), metric(u0 + du) - metric(u0), sigma)
        assert learner.record(du, weight)
        with torch.no_grad():
            mean_change += torch.cat([(p - b).flatten() for p, b in zip(net.parameters(), before, strict=True)])
            for p, b in zip(net.parameters(), before, strict=True):
                p.copy_(b)
    mean_change /= draws
    cosine = torch.nn.functional.cosine_similarity(mean_change, true_gradient, dim=0)
    assert cosine > 0.9


def test_window_buffers_the_probe_increment_and_perturbation() -> None:
    desc = bench_description(2, (16, 16))
    ctl = AIController(AIConfig(**SMALL_NET, a_sigma=0.2, b_sigma=0.1, b_gamma=2.0, seed=4))
    ctl.reset(desc)
    image = np.ones((16, 16), dtype=np.float32)
    apply = ctl.start()
    probe = ctl.step(frame(0.5, image))
    assert probe.kind is CommandKind.MEASURE
    assert np.all(np.abs(probe.control - apply.control) <= 0.2 * 0.5 + 0.1)
    nxt = ctl.step(frame(0.7, image))
    assert nxt.kind is CommandKind.APPLY
    window = ctl.learner.window
    assert window.count == 1
    np.testing.assert_allclose(window.perturbations[0].numpy(), probe.control - apply.control, rtol=1e-6)
    assert float(window.weights[0]) == pytest.approx(2.0 * 0.2 / 0.2, rel=1e-6)
    assert float(window.extra[0, 0]) == pytest.approx(0.5)


def test_window_batched_gru_matches_torch_gru() -> None:
    torch.manual_seed(0)
    gru = torch.nn.GRU(7, 5).double()
    x = torch.randn(4, 7, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(1, 1, 5, dtype=torch.float64, requires_grad=True)
    ref_out, ref_final = gru(x[:, None], h0)
    out, final = gru_sequence(gru, x, h0)
    torch.testing.assert_close(out, ref_out[:, 0])
    torch.testing.assert_close(final, ref_final)
    weights = torch.randn(4, 5, dtype=torch.float64)
    params = [x, h0, *gru.parameters()]
    ref = torch.autograd.grad((ref_out[:, 0] * weights).sum() + ref_final.sum(), params)
    got = torch.autograd.grad((out * weights).sum() + final.sum(), params)
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b)


# --- exchanges and phases -------------------------------------------------------------------------


def test_two_step_probes_while_training_and_applies_only_in_inference() -> None:
    rig, ctl = tracking("ai", {"topology": "compact", "train_exchanges": 16, "threads": 1}, grid=64)
    sent = commands(ctl, rig, 30)
    kinds = [c.kind for c in sent]  # the answers to frames 1, 2, ... (the first APPLY is not among them)
    assert kinds[:16] == [CommandKind.MEASURE, CommandKind.APPLY] * 8
    assert set(kinds[16:]) == {CommandKind.APPLY}
    assert ctl.updates == 2  # 8 probes, N_ws = 4
    assert ctl.phase == "inference" and not ctl.training


def test_one_step_and_combined_exchange_patterns() -> None:
    rig, ctl = tracking("ai-onestep", {"topology": "compact", "train_exchanges": 10}, grid=64)
    assert {c.kind for c in commands(ctl, rig, 20)} == {CommandKind.APPLY}
    assert ctl.updates == 2  # increments 2..9 (the first measures no perturbation), N_ws = 4
    rig, ctl = tracking("ai-spgd", {"topology": "compact", "train_exchanges": 8}, grid=64)
    kinds = [c.kind for c in commands(ctl, rig, 16)]
    assert kinds == [CommandKind.MEASURE, CommandKind.APPLY] * 8  # SPGD on w keeps probing
    hold = {"topology": "compact", "train_exchanges": 8, "ai_spgd_inference": "hold"}
    rig, ctl = tracking("ai-spgd", hold, grid=64)
    kinds = [c.kind for c in commands(ctl, rig, 16)]
    assert kinds == [CommandKind.MEASURE, CommandKind.APPLY] * 4 + [CommandKind.APPLY] * 8


@pytest.mark.parametrize("gains", [None, (3.0, 7.0)])
def test_combined_mode_is_spgd_until_the_first_weight_update(gains) -> None:
    """u = w + v with v = 0 from the zero-initialized output layer: the first N_ws steps are SPGD's, with
    SPGD's own gain schedule (section 2.4: the tracking SPGD defaults 20 / 50, or spgd_a/b_gamma), not the
    AI's gamma (0 / 1 on the tracking rig)."""
    rig = make_rig("tracking", overrides={"grid": 64})
    settings = {"topology": "compact"}
    if gains:
        settings.update(spgd_a_gamma=gains[0], spgd_b_gamma=gains[1])
    ai = build_ai_controller("ai-spgd", rig.describe(), settings, 7)
    c = ai.config
    a_gamma, b_gamma = gains or (SPGD_DEFAULTS["tracking"]["a_gamma"], SPGD_DEFAULTS["tracking"]["b_gamma"])
    assert (a_gamma, b_gamma) != (c.a_gamma, c.b_gamma)
    spgd = SPGD(SPGDConfig(a_sigma=c.a_sigma, b_sigma=c.b_sigma, mu=c.mu, a_gamma=a_gamma, b_gamma=b_gamma, seed=7))
    a = commands(ai, rig, 8)
    b = commands(spgd, make_rig("tracking", overrides={"grid": 64}), 8)
    assert not np.allclose(a[-1].control, b[-1].control, rtol=0, atol=1e-12)  # after the update v != 0
    for x, y in zip(a[:-1], b[:-1], strict=True):
        np.testing.assert_allclose(x.control, y.control, rtol=0, atol=1e-12)
        assert x.kind is y.kind


def test_set_training_switches_between_phases() -> None:
    rig, ctl = tracking("ai", {"topology": "compact"}, grid=64)
    phases = []

    def on_frame(f, c) -> None:
        phases.append(ctl.phase)
        if len(phases) == 10:
            ctl.set_training(False)

    run_inprocess(rig, ctl, 20, on_frame=on_frame)
    assert phases[:10] == ["train"] * 10 and phases[10:] == ["inference"] * 10


# --- behaviour on the tracking system (section 3.1, figure 6) ---------------------------------------


def tracking_run(seed: int, train: int, infer: int, overrides: dict | None = None, **plant) -> dict:
    """Train on the circle for ``train`` exchanges, then ``infer`` inference steps.

    Returns the mean J per phase and, as a baseline, the mean J of holding the control of the switch.
    """
    rig = make_rig("tracking", seed=seed, overrides=plant)
    ctl = build_ai_controller("ai", rig.describe(), {"train_exchanges": train, **(overrides or {})}, seed)
    sent = []
    result = run_inprocess(rig, ctl, train + infer, on_frame=lambda f, c: sent.append(c))
    phases = {p["name"]: p["mean_metric"] for p in result.summary["phases"]}
    frozen = sent[train - 1].control  # the control when training stopped
    times = np.arange(train // 2 + 1, train // 2 + 1 + infer) * rig.config.time_step_s
    frozen_metric = float(np.mean([rig.analytic_metric(frozen, t) for t in times]))
    return {**phases, "frozen": frozen_metric, "updates": ctl.updates}


@pytest.mark.long
def test_soft_training_learns_to_track_short() -> None:
    """CI variant: after 3000 training steps the network alone follows the spot for half a revolution."""
    r = tracking_run(1, 6000, 1500, {"threads": 1})
    assert r["frozen"] < 0.5  # holding the last control would lose the spot
    assert r["inference"] >= 0.65  # no control: 0.42


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_soft_training_holds_the_spot_after_training_stops(seed: int) -> None:
    """Figure 6 (a, b): 6000 training steps on the paper's 256 x 256 rig, then a full revolution of inference."""
    r = tracking_run(seed, 12000, 3000, {"threads": 1})
    assert r["frozen"] < 0.5
    assert r["inference"] >= 0.8  # no control: 0.42


# --- persistence, determinism, devices ----------------------------------------------------------------


def test_save_and_load_give_identical_outputs(tmp_path) -> None:
    rig, ctl = tracking("ai", {"topology": "compact", "train_exchanges": 120}, seed=3, grid=64)
    commands(ctl, rig, 120)
    ctl.save(tmp_path / "ai.pt")
    assert AIController.load(tmp_path / "ai.pt").config == ctl.config  # the config that made the weights
    loaded = AIController.load(tmp_path / "ai.pt", train_exchanges=0)
    ctl.config = ctl.config.model_copy(update={"train_exchanges": 0})
    outs = [commands(c, make_rig("tracking", seed=3, overrides={"grid": 64}), 40) for c in (ctl, loaded)]
    for a, b in zip(*outs, strict=True):
        assert np.array_equal(a.control, b.control) and a.kind is b.kind
    for a, b in zip(ctl.learner.network.state_dict().values(), loaded.learner.network.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)


def test_a_seed_gives_the_same_commands_bit_for_bit() -> None:
    runs = []
    for seed in (5, 5, 6):
        rig, ctl = tracking("ai", {"topology": "compact"}, seed=seed, grid=64)
        runs.append(np.array([c.control for c in commands(ctl, rig, 60)]))
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


@pytest.mark.gpu
def test_cuda_gives_the_cpu_commands_to_float_tolerance() -> None:
    runs = []
    for device in ("cpu", "cuda"):
        rig, ctl = tracking("ai", {"topology": "compact", "device": device}, seed=2, grid=64)
        runs.append(np.array([c.control for c in commands(ctl, rig, 80)]))
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-4, atol=1e-5)


# --- configuration, topology, Zernike space ------------------------------------------------------------


def test_registry_names_and_invalid_settings() -> None:
    desc = make_rig("tracking").describe()
    assert build_ai_controller("ai-onestep", desc, {}, 0).config.algorithm == "one_step"
    assert build_ai_controller("ai-spgd", desc, {}, 0).config.algorithm == "ai_spgd"
    ai = build_ai_controller("ai", desc, {"strategy": "aggressive"}, 4)
    assert ai.config.algorithm == "two_step" and ai.config.seed == 4 and ai.config.learning_rate == 1e-2
    with pytest.raises(ControllerConfigError, match="learning_rate"):
        build_ai_controller("ai", desc, {"learning_rate": -1}, 0)
    with pytest.raises(ControllerConfigError, match="magic"):
        build_ai_controller("ai", desc, {"magic": 1}, 0)
    with pytest.raises(ControllerConfigError, match="runs algorithm two_step"):
        build_ai_controller("ai", desc, {"algorithm": "one_step"}, 0)
    with pytest.raises(ControllerConfigError, match="geometry"):
        build_ai_controller("ai", desc, {"space": "zernike"}, 0)
    too_coarse = build_ai_controller("ai", desc, {"conv_strides": (64, 1, 1)}, 0)
    with pytest.raises(ControllerConfigError, match="does not fit"):
        too_coarse.reset(desc)


def test_presets_fill_only_what_is_not_given() -> None:
    soft = AIConfig()
    assert (soft.learning_rate, soft.mu, soft.optimizer, soft.l2_gain) == (1e-3, 1.0, "momentum", 1e-3)
    aggressive = AIConfig(strategy="aggressive", mu=0.7)
    assert (aggressive.learning_rate, aggressive.mu, aggressive.l2_gain) == (1e-2, 0.7, 0.0)
    assert aggressive.smoothness_gain > 0
    assert AIConfig(topology="compact").gru_units == 64


def test_parameter_counts_of_the_topologies() -> None:
    desc = bench_description(57, (256, 256))
    paper = AIController(AIConfig())
    paper.reset(desc)
    net = paper.learner.network
    f, e, h, d, k = net.num_features, 1 + 57, 570, 342, 57
    conv = parameter_count(net.features)
    assert paper.parameter_count() == conv + 3 * h * (f + e + h + 2) + (h * d + d) + (d * d + d) + (d * k + k)
    compact = AIController(AIConfig(topology="compact"))
    compact.reset(desc)
    assert 5e4 <= compact.parameter_count() <= 7e4


def test_zernike_space_commands_lie_in_the_span_of_r() -> None:
    """u = u_0 + u_Z R: every command minus the offset (the geometric focus here) is in the row space of R."""
    desc = hex_description()
    ctl = build_ai_controller("ai", desc, {**SMALL_NET, "space": "zernike", "train_exchanges": 6}, 1)
    ctl.reset(desc)
    r = ctl.space.basis.matrix
    np.testing.assert_allclose(ctl.space.offset, focus_command(desc))
    image = np.random.default_rng(0).random((16, 16)).astype(np.float32)
    sent = [ctl.start()]
    for metric in np.linspace(0.2, 0.6, 12):
        sent.append(ctl.step(SimpleNamespace(metric=float(metric), image=image, control=sent[-1].control)))
    for action in sent:
        relative = action.control - ctl.space.offset
        coefficients = np.linalg.lstsq(r.T, relative, rcond=None)[0]
        np.testing.assert_allclose(coefficients @ r, relative, atol=1e-9)
    assert any(np.any(a.control != ctl.space.offset) for a in sent)


def test_network_replicas_share_weights() -> None:
    net = build_network(TopologySpec((16, 16), 2, 3, (2, 2, 2), (3, 3, 3), (1, 1, 1), (2, 2, 2), 5, 4), 0)
    learner = Learner(net.spec, seed=0, device="cpu", window=2, update_every=2, optimizer="sgd", learning_rate=0.1,
                      momentum=0.0, smoothness_gain=0.0, l2_gain=0.0, network=net)
    assert learner.inference.network is learner.update.replica.network is net
