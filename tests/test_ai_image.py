"""The AI controller's image path (issue 13): diagnostics against known laws, conditioning, supervised bound.

- The diagnostics (controller.ai.diagnostics) recover the gain of a hand-made image -> control law
  exactly, and the image share of networks that use only the image or nothing of it.
- A freshly initialized network of the ``image`` conditioning responds to the spot's position on
  real fast-beam frames; the ``paper-literal`` network (section 2.2 as written: a 1 x 1 feature map
  and a zero output layer) does not, and this test says so instead of excusing it.
- A short fast-beam run keeps its image law and most of its training J in inference.
- The supervised fit (controller.ai.supervised) learns the tracking rig's image -> increment law
  from a recorded SPGD run: positive R^2 on held-out frames, none with the images blanked.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from controller.ai.diagnostics import Diagnostics
from controller.ai.supervised import supervised_fit
from controller.registry import build_controller
from controller.space import ControlSpace
from controller.spgd import SPGD, SPGDConfig
from controller.zernike import ZernikeBasis, focus_command
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol.messages import FrameFlag, ImageSpec
from tests.helpers import hex_description

FRESH_SENSITIVITY_FLOOR = 1e-3
"""rad RMS of tilt per pixel of spot shift; a fresh image-conditioned Zernike network measured 0.0125
(seed 3, fast beam), the paper-literal network exactly 0."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def spot(cx: float, cy: float, n: int = 32, width: float = 2.0) -> np.ndarray:
    y, x = np.mgrid[0:n, 0:n]
    return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / width**2).astype(np.float32)


class CentroidLaw:
    """A stand-in network: output = -g * reference * (centroid - centre) on the two tilt coefficients."""

    def __init__(self, k: int, gain: float, reference: float, image_weight: float = 1.0, state_weight: float = 0.0):
        self.spec = SimpleNamespace(output="absolute", num_outputs=k)
        self.gain, self.reference, self.k = gain, reference, k
        self.image_weight, self.state_weight = image_weight, state_weight

    def variants(self, images, extra, state):
        out = torch.zeros(images.shape[0], self.k, dtype=torch.float64)
        n = images.shape[-1]
        grid = torch.arange(n, dtype=torch.float64)
        for i, im in enumerate(images[:, 0].double()):
            total = im.sum()
            cx, cy = (im.sum(0) * grid).sum() / total, (im.sum(1) * grid).sum() / total
            c = (n - 1) / 2
            out[i, 0] = -self.gain * self.reference * (cx - c) * self.image_weight
            out[i, 1] = -self.gain * self.reference * (cy - c) * self.image_weight
            out[i, 2] = self.state_weight * float(state.sum())
        return out.float(), images.reshape(images.shape[0], -1)[:, ::37].float()


def _diagnose(network, space, description, images, states) -> dict:
    d = Diagnostics(network, space, description, every=1)
    extra = torch.zeros(1, 1 + space.dimension)
    for image, state in zip(images, states, strict=True):
        d.sample(torch.from_numpy(image)[None, None], extra, torch.full((1, 1, 4), state), training=True)
    return d.summary()["train"]


def test_diagnostics_recover_a_known_image_law() -> None:
    desc = replace(hex_description(), image=ImageSpec(32, 32, 0.003125, -0.05, -0.05))
    space = ControlSpace(desc, "zernike", offset="focus")
    reference = space.rig_tilt_gain(desc)
    rng = np.random.default_rng(1)
    images = [spot(15.5 + dx, 15.5 + dy) for dx, dy in rng.uniform(-3, 3, (10, 2))]
    law = _diagnose(CentroidLaw(space.dimension, 0.4, reference), space, desc, images, np.zeros(10))
    assert law["tilt_gain_ratio"] == pytest.approx(0.4, rel=0.02)
    assert law["image_sensitivity"] == pytest.approx(0.4 * reference, rel=0.02)
    assert law["image_share"] == pytest.approx(1.0)
    # A law that pushes the spot away (positive feedback) has a negative tilt gain.
    away = _diagnose(CentroidLaw(space.dimension, -0.4, reference), space, desc, images, np.zeros(10))
    assert away["tilt_gain_ratio"] == pytest.approx(-0.4, rel=0.02)
    # An output that moves with the GRU state only: the image explains none of it.
    blind = _diagnose(CentroidLaw(space.dimension, 0.4, reference, image_weight=0.0, state_weight=1.0), space,
                      desc, images, rng.normal(size=10))
    assert blind["image_sensitivity"] == 0.0 and blind["image_share"] == 0.0
    # Sampled "features" of pixels the spot never reaches are constant: counted as dead.
    assert law["dead_features"] > 0 and law["features"] == images[0].size // 37 + 1


def fast_beam(seed: int, **plant):
    settings = dict(screens="infinite", num_screens=6, wind_speed_m_s=6.0, cn2=1e-15, fft_threads=1, **plant)
    return make_rig("beam", preset="fast", overrides=settings, rig_name="beam", seed=seed)


@pytest.fixture(scope="module")
def beam_frames():
    rig = fast_beam(7)
    rig.configure()
    description = rig.describe()
    focus = focus_command(description)
    return description, [rig.measure(focus, i * 2e-3) for i in range(12)]


@pytest.mark.parametrize("conditioning", ["image", "paper-literal"])
def test_a_fresh_network_responds_to_the_spot_on_real_beam_frames(beam_frames, conditioning: str) -> None:
    description, frames = beam_frames
    ctl = build_controller("ai", description, {"space": "zernike", "conditioning": conditioning}, seed=3)
    ctl.reset(description)
    d = Diagnostics(ctl.learner.network, ctl.space, description, every=1)
    for metric, image in frames:
        ctl.learner.load_image(image)
        ctl.learner.set_extra(metric, np.zeros(ctl.space.dimension))
        d.sample(ctl.learner.image, ctl.learner.extra, ctl.learner.inference.state, training=True)
    s = d.summary()["train"]
    dead_fraction = s["dead_features"] / s["features"]
    if conditioning == "image":
        assert s["image_sensitivity"] > FRESH_SENSITIVITY_FLOOR and s["image_share"] > 0.5
        # Linear convolutions with zero biases: only features over never-lit corners are constant.
        assert dead_fraction < 0.02
    else:
        # Expected to fail the image-path criteria: section 2.2's stack ends in a 1 x 1 x 16 map of
        # ReLU features with PyTorch's random biases, and the zero output layer makes U ignore them.
        assert s["features"] == 16 and s["image_sensitivity"] < FRESH_SENSITIVITY_FLOOR
        assert dead_fraction > 0.25


def test_diagnostics_leave_the_commands_bit_for_bit() -> None:
    runs = []
    for every in (0, 3):
        rig = make_rig("tracking", seed=2, overrides={"grid": 64})
        ctl = build_controller("ai", rig.describe(), {"topology": "compact", "diagnostics_every": every}, seed=2)
        out = []
        run_inprocess(rig, ctl, 120, on_frame=lambda f, c, out=out: out.append(c.control.copy()))
        runs.append(np.array(out))
        assert (ctl.diagnostics_report() is None) == (every == 0)
    np.testing.assert_array_equal(runs[0], runs[1])


def test_the_image_conditioning_starts_focused_and_stays_in_its_bound() -> None:
    rig = fast_beam(5)
    description = rig.describe()
    ctl = build_controller("ai", description, {"space": "channels", "channel_scale": None, "output_bound": 0.5,
                                               "train_exchanges": 60}, seed=5)
    commands = []
    run_inprocess(rig, ctl, 90, on_frame=lambda f, c: commands.append(c))
    focus = focus_command(description)
    applies = [c for c in commands if c.kind.name == "APPLY"]
    x = np.array([ctl.space.from_rig(c.control) for c in applies])
    assert np.all(np.abs(x) <= 0.5 + 1e-9) and np.any(np.abs(x) > 0)
    np.testing.assert_allclose(ctl.space.to_rig(np.zeros(ctl.space.dimension)), focus)


@pytest.mark.parametrize("basis", ["space", "zernike"])
def test_modal_probes_lie_in_the_zernike_modes_within_their_amplitude(basis: str) -> None:
    """``probe_basis = "zernike"`` on the channels: each probe (MEASURE minus the APPLY before it, in rig units)
    is a combination of the Q = 14 Zernike modes with every coefficient within the amplitude sigma; the
    per-channel probes of ``space`` are not (their least-squares residual is most of the probe)."""
    rig = fast_beam(6)
    description = rig.describe()
    ctl = build_controller("ai", description, {"space": "channels", "channel_scale": "aperture",
                                               "probe_basis": basis, "a_sigma": 0.08, "b_sigma": 0.01}, seed=6)
    commands = []
    run_inprocess(rig, ctl, 40, on_frame=lambda f, c: commands.append(c))
    modes = ZernikeBasis.from_description(description, 4).matrix  # (14, 57), independent of the controller's copy
    fits, residuals = [], []
    for before, probe in zip(commands[:-1], commands[1:], strict=True):
        if before.kind.name == "APPLY" and probe.kind.name == "MEASURE":
            du = np.asarray(probe.control) - np.asarray(before.control)
            xi, *_ = np.linalg.lstsq(modes.T, du, rcond=None)
            fits.append(xi)
            residuals.append(np.linalg.norm(du - xi @ modes) / np.linalg.norm(du))
    assert len(fits) >= 15
    # The paper's widths 10K / 6K count what the network can learn: the Q = 14 probe modes, else K = 57 channels.
    assert (ctl.topology()["gru_units"], ctl.topology()["dense_units"]) == ((140, 84) if basis == "zernike"
                                                                            else (570, 342))
    if basis == "zernike":
        assert max(residuals) < 1e-9
        assert np.max(np.abs(fits)) <= 0.08 + 0.01 + 1e-9 and np.std(fits) > 0.02  # uniform in +-sigma, sigma ~0.09
    else:
        assert min(residuals) > 0.5


def test_modal_probes_are_a_channels_setting() -> None:
    from controller.settings import ControllerConfigError

    description = fast_beam(6).describe()
    for name, settings in (("ai", {"space": "zernike", "probe_basis": "zernike"}),
                           ("ai-spgd", {"space": "channels", "probe_basis": "zernike"})):
        with pytest.raises(ControllerConfigError, match="probe_basis = zernike"):
            build_controller(name, description, settings, seed=6)


SHORT_RUN_INFERENCE_FRACTION = 0.7
"""Inference mean J over training mean J that the short fast-beam run must keep (seed 12: measured 0.92;
training 0.589, inference 0.543)."""
SHORT_RUN_GAIN_FLOOR = 0.04
"""Tilt gain ratio (diagnostics) the trained network must keep in inference (seed 12: measured 0.136; a
network whose output ignores the image has exactly 0)."""


@pytest.mark.long
def test_a_short_fast_run_keeps_its_image_law_in_inference() -> None:
    """100 ms of training (figure 8's periodic screens), then 50 ms of inference, Zernike space."""
    rig = make_rig("beam", preset="fast", rig_name="beam", seed=12, overrides=dict(
        screens="periodic", screen_cells=256, subharmonics=0, num_screens=5, wind_speed_m_s=5.0, cn2=1e-15,
        fft_threads=2))
    train_steps, infer_steps = 2000, 1000
    ctl = build_controller("ai", rig.describe(), {"space": "zernike", "train_exchanges": 2 * train_steps,
                                                  "diagnostics_every": 25}, seed=12)
    metrics = {"train": [], "inference": []}
    run_inprocess(rig, ctl, 2 * train_steps + infer_steps, on_frame=lambda f, c: None if f.flags & FrameFlag.PROBE
                  else metrics["train" if len(metrics["train"]) < train_steps else "inference"].append(f.metric))
    train, inference = float(np.mean(metrics["train"])), float(np.mean(metrics["inference"]))
    diag = ctl.diagnostics_report()["summary"]["inference"]
    assert inference >= SHORT_RUN_INFERENCE_FRACTION * train, (train, inference)
    assert diag["tilt_gain_ratio"] > SHORT_RUN_GAIN_FLOOR, diag


SUPERVISED_R2_FLOOR = 0.4
"""Held-out R^2 of the tracking rig's SPGD increments (both coordinates) the fit must reach (seed 4: measured
0.86 and 0.71). The slow SPGD (gains 2 / 1, mean J 0.79) lags the spot, so the image shows where it goes."""


def _tracking_spgd(frames: int, a_gamma: float = 2.0, b_gamma: float = 1.0):
    rig = make_rig("tracking", seed=4, overrides={"grid": 64})
    spgd = SPGD(SPGDConfig(a_sigma=0.1, b_sigma=0.05, a_gamma=a_gamma, b_gamma=b_gamma, seed=4))
    images, controls, metrics = [], [], []

    def keep(f, c) -> None:
        if not f.flags & FrameFlag.PROBE:
            images.append(np.array(f.image))
            controls.append(np.array(f.control, dtype=np.float64))
            metrics.append(f.metric)

    run_inprocess(rig, spgd, 2 * frames, on_frame=keep)
    return rig.describe(), np.stack(images), np.stack(controls), np.asarray(metrics)


@pytest.fixture(scope="module")
def recorded_spgd():
    """One recorded SPGD run for both cases below (supervised_fit only reads it)."""
    return _tracking_spgd(6000)


@pytest.mark.long
@pytest.mark.parametrize("blank", [False, True])
def test_the_supervised_fit_learns_the_tracking_law_from_a_recorded_run(recorded_spgd, blank: bool) -> None:
    description, images, controls, metrics = recorded_spgd
    if blank:
        images = np.zeros_like(images)  # the defect: no image information reaches the network
    ctl = build_controller("ai", description, {"topology": "compact", "train_exchanges": 0}, seed=4)
    ctl.reset(description)
    report = supervised_fit(ctl, images, controls, metrics, horizon=20, epochs=6, sequence=8, batch=16, seed=4)
    r2 = np.asarray(report["r2_holdout"])
    if blank:
        assert np.all(r2 < SUPERVISED_R2_FLOOR), r2
    else:
        assert np.all(r2 > SUPERVISED_R2_FLOOR), r2
        assert report["best_epoch"] >= 1
