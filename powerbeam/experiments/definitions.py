"""The paper's numerical experiments (section 3, figures 6 and 8-11) as lists of runs, per preset.

Presets:

- ``paper``: the paper's numbers: beam preset ``paper`` (1024 x 1024 over 0.8 m, 256 x 256 PVA
  image), full durations, winds 1..6 m/s in the sweep, more seeds for figure 6;
- ``fast``: the beam preset ``fast`` (256 x 256, 64 x 64 PVA image), the paper's durations for
  figures 8-10, figure 11 at figure 10's durations on winds {1, 3.5, 6} m/s (docs/results.md says what each
  gives up);
- ``tiny``: a few dozen steps of everything (seconds), for the tests.

Settings the paper leaves open are named here (docs/results.md lists them with their reasons).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace

from powerbeam.experiments.spec import ExperimentError, Role, RunSpec

PRESETS = ("tiny", "fast", "paper")
BEAM_PRESET = {"tiny": "fast", "fast": "fast", "paper": "paper"}
"""plant.beam preset of each experiment preset."""

STEP_S = 5e-5
"""Beam time step (section 3.2): one APPLY; an SPGD iteration or a two-step training step is one step."""


def ms(milliseconds: float) -> int:
    """Beam time steps in ``milliseconds`` of simulated time."""
    return round(milliseconds * 1e-3 / STEP_S)


# --- controller settings --------------------------------------------------------------------------

CONDITIONINGS = ("image", "paper-literal")
"""``image`` (default): the AI conditioning that keeps the image path open (controller.ai.config.BEAM_IMAGE),
SPGD starting from the geometric focus like the AI, and beside every AI run the focus held, SPGD and
the SPGD clone; ``paper-literal``: the section 2.2 network and the run list these experiments had
before it (docs/results.md reproduces those numbers)."""

DIAGNOSTICS_EVERY = {"beam": 50, "tracking": 20}
"""Steps between the AI diagnostics' samples (controller.ai.diagnostics) in every experiment run."""

# paper-literal (the settings of the earlier experiments; docs/results.md "paper-literal"):
AI_ZERNIKE = dict(space="zernike", zernike_order=4, a_sigma=0.3, b_sigma=0.05)
"""Figures 8, 9: Q = 14 Zernike coefficients (N_Z = 4, section 2.6), perturbations as the beam AI defaults."""
AI_CHANNELS = dict(space="channels", channel_scale="aperture", a_sigma=0.2, b_sigma=0.05)
"""Figures 10, 11: piston/tip-tilt (K = 57) with SPGD's beam amplitudes and its 2/d tilt scale."""
SOFT_BEAM_RATE = 0.1
"""Soft learning rate in Zernike space (Q = 14), tuned on the fast beam (docs/results.md): the paper's 1e-3
does not move the output measurably in 800 ms with this objective's scaling and momentum SGD."""
SOFT_CHANNELS_RATE = 0.05
"""Soft learning rate on the K = 57 channels: the dense layers are 6K = 342 wide instead of 84, so one
update moves the output more; at 0.1 the soft AI of figure 10 collapsed (mean J 0.07 in training)."""
AGGRESSIVE_CHANNELS_RATE = 0.3
"""Aggressive rate (plain SGD, mu = 0.5, no L2) on the channels: the paper's ratio 1e-2 / 1e-3 = 10 over
the soft rate diverges here (0.5: J fell to 0.005 within 100 ms; 1.0: 0.006 over the run); 0.3 is the
largest tried that stays stable."""


def l2_for(rate: float) -> float:
    """The L2 gain scaled with a raised learning rate, so the weight decay per update stays the paper's
    (gamma_L = 1e-3 at rate 1e-3, section 3.2). At gamma_L = 1e-3 and rate 0.1 the decay outweighed the
    SPGD term on every layer but the output's: the convolution, GRU and dense weights shrank ~100x within
    800 ms and the trained network's output no longer depended on its input (docs/results.md)."""
    return 1e-3 * 1e-3 / rate


LITERAL = dict(conditioning="paper-literal")
AI_ZERNIKE_SOFT = dict(AI_ZERNIKE, **LITERAL, strategy="soft", learning_rate=SOFT_BEAM_RATE,
                       l2_gain=l2_for(SOFT_BEAM_RATE))
AI_CHANNELS_SOFT = dict(AI_CHANNELS, **LITERAL, strategy="soft", learning_rate=SOFT_CHANNELS_RATE,
                        l2_gain=l2_for(SOFT_CHANNELS_RATE))
AI_CHANNELS_AGGRESSIVE = dict(AI_CHANNELS, **LITERAL, strategy="aggressive", learning_rate=AGGRESSIVE_CHANNELS_RATE)
LITERAL_TRACKING_NETWORK = dict(LITERAL)
"""Figure 6's literal network: the tracking scenario's paper-literal defaults (controller.ai.config.LITERAL_NETWORK)."""

# image (the defaults of controller.ai.config.SCENARIO_DEFAULTS["beam"]["image"]; the experiments name
# only the space, the strategy and the channels' scale):
IMAGE_ZERNIKE = dict(space="zernike", zernike_order=4, strategy="soft")
IMAGE_CHANNELS = dict(space="channels", channel_scale="aperture", a_sigma=0.2, b_sigma=0.03)
"""On the K = 57 channels the image conditioning's a_sigma = 0.08 probes at 0.7x the dJ ~ 0.01 (1 - J) rule
(figure 10, seeds 101, 102); 0.2 / 0.03 probes at 1.7-1.9x it, as 0.08 does in Zernike space (2.5x)."""
PROBES = ("channels", "zernike")
"""How the AI runs on the channels (figures 10, 11) probe: ``channels`` (the paper: one perturbation per channel),
``zernike`` (beyond the paper: :data:`MODAL_PROBES`)."""
MODAL_PROBES = dict(probe_basis="zernike", a_sigma=0.08, b_sigma=0.01)
"""``--probes zernike``: the Q = 14 Zernike modes as probes of the K = 57 channel network, at the Zernike
network's amplitudes, the network 10Q / 6Q wide (controller.ai.config.AIConfig.probe_basis; chosen on figure 10,
seeds 101, 102: docs/results.md)."""
GRADIENT_CHANNELS = dict(IMAGE_CHANNELS, strategy="soft", gradient_basis="zernike", gradient_leak=1e-3)
"""The probe-regression learner on the K = 57 channels: while it trains it is SPGD with these amplitudes and
SPGD's beam gains (controller.ai.gradient); G on the Q = 14 modes and a leak of 1e-3 per step towards the focus
in inference, chosen on figure 10's turbulence, seeds 101 and 102 (docs/results.md, "Issue 33": the channel
gradient without a leak kept 0.114 in inference on seed 101, the modal one with it 0.229 / 0.310 on 101 / 102)."""
GRADIENT_ZERNIKE = dict(IMAGE_ZERNIKE, a_sigma=0.2, b_sigma=0.03)
"""The probe-regression learner in Zernike space (figures 8, 9): SPGD's Zernike amplitudes and gains while it trains."""
SPGD_FROM_FOCUS = dict(offset="focus")
"""SPGD starts where the AI starts (the geometric focus), so the two compare on the same footing."""
SPGD_ZERNIKE = dict(SPGD_FROM_FOCUS, space="zernike", zernike_order=4)
"""Figures 8, 9: SPGD in the AI's Zernike space (controller.spgd.ZERNIKE_DEFAULTS), the clone's teacher."""
CENTROID = dict(gain=0.2)
"""The classical reference's integrator gain (controller.centroid): 0.05-0.2 gave the same J on figure 8's
turbulence (seed 101: 0.72); 0.2 corrects a displacement in ~5 steps (0.25 ms)."""
BOUND_FIT = {"tiny": dict(horizon=2, epochs=1, sequence=2, batch=2),
             "fast": dict(horizon=50, epochs=3, sequence=8, batch=16),
             "paper": dict(horizon=50, epochs=3, sequence=8, batch=16)}
"""SPGD-clone training (controller.ai.supervised.supervised_fit) per preset."""

# --- durations (time steps) --------------------------------------------------------------------------

TRACKING_STEPS = {"tiny": (100, 150), "fast": (6000, 9000), "paper": (6000, 9000)}
"""Figure 6 (train, total): 12 000 training exchanges = 6000 steps = 2 revolutions, then 1 revolution inferring."""
FIG6_SEEDS = {"tiny": (1, 1), "fast": (3, 1), "paper": (8, 3)}
"""Figure 6 seeds (tuned network, literal network), counted from --seed."""
FIG8_STEPS = {"tiny": (40, 80), "fast": (ms(800), ms(1600)), "paper": (ms(800), ms(1600))}
FIG9_STEPS = {"tiny": (40, 80), "fast": (ms(1000), ms(1600)), "paper": (ms(1000), ms(1600))}
FIG10_STEPS = {"tiny": (40, 80), "fast": (ms(1200), ms(1600)), "paper": (ms(1200), ms(1600))}
FIG11_STEPS = {"tiny": (30, 50), "fast": (ms(1200), ms(1600)), "paper": (ms(5000), ms(10000))}
"""Figure 11 (train, total): SPGD runs the training window; the AI trains, then infers to the total. The fast
preset trains figure 10's 1200 ms and infers 400 ms (issue 33; it was 200 + 100 ms, 1/6 of figure 10's
training: docs/results.md)."""
FIG11_CN2 = {"tiny": (5e-16, 1.5e-15), "fast": (5e-16, 1e-15, 1.5e-15), "paper": (5e-16, 1e-15, 1.5e-15)}
FIG11_WIND = {"tiny": (3.5,), "fast": (1.0, 3.5, 6.0), "paper": (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)}

# --- recording (frames recorded every n-th; commands always all) ----------------------------------------
RECORD_BEAM = {"tiny": 1, "fast": 1, "paper": 10}
"""The paper preset's frames are 256 KiB (256 x 256 float32): every 10th keeps figure 8 near 2 GB."""
RECORD_SWEEP = {"tiny": 1, "fast": 1, "paper": 500}
"""Figure 11 on the paper preset is 12.6 million exchanges: every 500th frame is ~6 GB."""
RECORD_TRACKING = {"tiny": 1, "fast": 10, "paper": 10}
"""Tracking frames are 256 KiB too (the 256 x 256 scene): every 10th frame is ~1 GB for figure 6."""


@dataclass(frozen=True)
class Experiment:
    """One figure of section 3: its runs per preset, seed and conditioning, and what the paper reports."""

    name: str
    title: str
    paper: dict[str, str]
    """The paper's statements and numbers, keyed like the experiment's summary numbers."""
    build: Callable[[str, int, str], list[RunSpec]]
    default_workers: int = 1
    multi_seed: bool = True
    """Whether ``--seeds N`` repeats the run list per seed (figure 6 has its own seed list)."""


def _fig6(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    train, total = TRACKING_STEPS[preset]
    tuned_seeds, literal_seeds = FIG6_SEEDS[preset]
    runs = [RunSpec(experiment="fig6", name=f"none-s{seed}", label="no control", scenario="tracking",
                    controller="none", role=Role.OPEN, seed=seed, steps=total, record_every=RECORD_TRACKING[preset])]
    for network, count, extra in (("tuned", tuned_seeds, {}), ("literal", literal_seeds, LITERAL_TRACKING_NETWORK)):
        for strategy in ("soft", "aggressive"):
            for s in range(seed, seed + count):
                runs.append(RunSpec(
                    experiment="fig6", name=f"ai-{strategy}-{network}-s{s}", label=f"AI {strategy} ({network} network)",
                    scenario="tracking", controller="ai", role=Role.LEARNER, seed=s, steps=total, train_steps=train,
                    settings={"strategy": strategy, **extra}, group=f"{strategy}-{network}",
                    record_every=RECORD_TRACKING[preset],
                ))
    return runs


def _references(common: dict, seed: int, suffix: str, train: int, total: int, spgd: dict, ai: dict,
                fit: dict, image: bool) -> list[RunSpec]:
    """No compensation, and with the image conditioning the focus held, SPGD (iterating for ``train`` steps,
    then held), the SPGD clone (the AI network fitted to imitate that SPGD run, then inference only: a reference,
    not a bound on what training can reach) and the classical focus + centroid-tilt law (controller.centroid)."""
    runs = [RunSpec(name=f"none-{suffix}", label="no compensation", controller="none", role=Role.OPEN, steps=total,
                    **common)]
    if not image:
        return runs
    runs += [
        RunSpec(name=f"focus-{suffix}", label="focus held (no compensation)", controller="none", role=Role.FOCUS,
                steps=total,
                settings={"control": "focus"}, **common),
        RunSpec(name=f"spgd-{suffix}", label="SPGD", controller="spgd", role=Role.SPGD, steps=total,
                train_steps=train, settings=spgd, **common),
        RunSpec(name=f"clone-{suffix}", label="SPGD clone (supervised)", controller="ai", role=Role.CLONE,
                steps=total,
                train_steps=0, settings=ai, teacher=f"spgd-{suffix}", fit=fit, **common),
    ]
    runs.append(RunSpec(name=f"centroid-{suffix}", label="focus + centroid tilt (classical)",
                        controller="centroid", role=Role.CENTROID, steps=total, settings=CENTROID, **common))
    return runs


def _gradient(common: dict, suffix: str, train: int, total: int, settings: dict) -> RunSpec:
    """The probe-regression learner (controller.ai.gradient; beyond the paper) beside the paper's AI."""
    return RunSpec(name=f"gradient-{suffix}", label="probe regression (beyond the paper)", controller="ai-gradient",
                   role=Role.GRADIENT, steps=total, train_steps=train, settings=settings, **common)


def _beam_pair(experiment: str, preset: str, seed: int, conditioning: str, plant: dict,
               steps: tuple[int, int]) -> list[RunSpec]:
    train, total = steps
    image = conditioning == "image"
    ai = IMAGE_ZERNIKE if image else AI_ZERNIKE_SOFT
    common = dict(experiment=experiment, scenario="beam", seed=seed, preset=BEAM_PRESET[preset],
                  plant=plant, record_every=RECORD_BEAM[preset])
    runs = _references(common, seed, f"s{seed}", train, total, SPGD_ZERNIKE, ai, BOUND_FIT[preset], image)
    runs.append(RunSpec(name=f"ai-soft-zernike-s{seed}", label="AI (soft, Zernike Q = 14)", controller="ai",
                        role=Role.LEARNER, steps=total, train_steps=train, settings=ai, **common))
    if image:
        runs.append(_gradient(common, f"s{seed}", train, total, GRADIENT_ZERNIKE))
    return runs


def _fig8(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    grid = 1024 if BEAM_PRESET[preset] == "paper" else 256
    # The paper's periodic screens are grid-sized (0.8 m: "10 complete cycles" in 1600 ms at 5 m/s), so
    # the turbulence repeats every 160 ms; plant.beam's default sizes them not to repeat at all.
    plant = dict(screens="periodic", screen_cells=grid, subharmonics=0, num_screens=5, wind_speed_m_s=5.0, cn2=1e-15)
    return _beam_pair("fig8", preset, seed, conditioning, plant, FIG8_STEPS[preset])


def _fig9(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    plant = dict(screens="infinite", num_screens=6, wind_speed_m_s=6.0, cn2=1e-15)
    return _beam_pair("fig9", preset, seed, conditioning, plant, FIG9_STEPS[preset])


def _fig10(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    train, total = FIG10_STEPS[preset]
    beam = BEAM_PRESET[preset]
    image = conditioning == "image"
    plant = dict(screens="infinite", wind_speed_m_s=4.0, cn2=1e-15)
    common = dict(experiment="fig10", scenario="beam", seed=seed, preset=beam, plant=plant,
                  record_every=RECORD_BEAM[preset])
    soft = dict(IMAGE_CHANNELS, strategy="soft") if image else AI_CHANNELS_SOFT
    aggressive = dict(IMAGE_CHANNELS, strategy="aggressive") if image else AI_CHANNELS_AGGRESSIVE
    runs = _references(common, seed, f"s{seed}", train, total, SPGD_FROM_FOCUS, soft, BOUND_FIT[preset], image)
    if not image:
        runs.append(RunSpec(name=f"spgd-s{seed}", label="SPGD", controller="spgd", role=Role.SPGD, steps=total,
                            train_steps=train, **common))
    runs += [
        RunSpec(name=f"ai-soft-s{seed}", label="AI soft", controller="ai", role=Role.LEARNER, steps=total,
                train_steps=train, settings=soft, group="a", **common),
        RunSpec(name=f"ai-aggressive-s{seed}", label="AI aggressive", controller="ai", role=Role.LEARNER, steps=total,
                train_steps=train, settings=aggressive, group="b", **common),
    ]
    if image:
        runs.append(_gradient(common, f"s{seed}", train, total, GRADIENT_CHANNELS))
    return runs


def fig11_group(cn2: float, wind: float) -> str:
    return f"cn2_{cn2:.1e}-w{wind:g}"


def _fig11(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    train, total = FIG11_STEPS[preset]
    beam = BEAM_PRESET[preset]
    image = conditioning == "image"
    ai = dict(IMAGE_CHANNELS, strategy="soft") if image else AI_CHANNELS_SOFT
    runs = []
    for cn2 in FIG11_CN2[preset]:
        for wind in FIG11_WIND[preset]:
            group = fig11_group(cn2, wind)
            common = dict(experiment="fig11", scenario="beam", seed=seed, preset=beam, group=group,
                          plant=dict(screens="infinite", wind_speed_m_s=wind, cn2=cn2),
                          record_every=RECORD_SWEEP[preset])
            suffix = f"{group}-s{seed}"
            runs += _references(common, seed, suffix, train, total, SPGD_FROM_FOCUS, ai, BOUND_FIT[preset], image)
            if not image:
                runs.append(RunSpec(name=f"spgd-{suffix}", label="SPGD", controller="spgd", role=Role.SPGD,
                                    steps=train, **common))
            runs.append(RunSpec(name=f"ai-{suffix}", label="AI soft", controller="ai", role=Role.LEARNER, steps=total,
                                train_steps=train, settings=ai, **common))
            if image:
                # Section 2.4's hedge: SPGD on w (its own gains) plus the network's v, trained together;
                # in inference SPGD keeps running on w (the paper's listing), the weights are frozen.
                runs.append(RunSpec(name=f"ai-spgd-{suffix}", label="AI + SPGD (combined, section 2.4; not pure "
                                    "inference)", controller="ai-spgd", role=Role.COMBINED, steps=total,
                                    train_steps=train, settings=ai, **common))
                runs.append(_gradient(common, suffix, train, total, GRADIENT_CHANNELS))
    return runs


TRANSFER_STEPS = {"tiny": (40, 30), "fast": (ms(1200), ms(400)), "paper": (ms(1200), ms(400))}
"""Transfer (train, inference) steps: figure 10's training window, then its inference window on the training
screens and, from a cold start (the focus, a zero GRU state), on each test condition."""
TRANSFER_PLANT = dict(screens="infinite", wind_speed_m_s=4.0, cn2=1e-15)
"""The training condition: figure 10's turbulence."""
TRANSFER_TESTS = {"same": (0, {}), "fresh-a": (1000, {}), "fresh-b": (2000, {}), "cn2": (1000, dict(cn2=1.5e-15)),
                  "wind": (1000, dict(wind_speed_m_s=6.0))}
"""Test conditions: (seed offset, plant changes). ``same``: the training screens from t = 0 again (a cold start on
what it trained on: the like-for-like reference of the others); fresh realizations of the same statistics (other
seeds); a neighbouring Cn2 and wind on a fresh realization."""
TRANSFER_LEARNERS = {Role.GRADIENT: ("ai-gradient", GRADIENT_CHANNELS),
                     Role.LEARNER: ("ai", dict(IMAGE_CHANNELS, strategy="soft"))}
"""The learners whose networks transfer: the probe-regression learner and the paper's AI (soft)."""


def _transfer(preset: str, seed: int, conditioning: str) -> list[RunSpec]:
    train, infer = TRANSFER_STEPS[preset]
    beam = BEAM_PRESET[preset]
    base = dict(experiment="transfer", scenario="beam", preset=beam, record_every=RECORD_BEAM[preset])
    runs = []
    for role, (controller, settings) in TRANSFER_LEARNERS.items():
        key = role.key
        runs.append(RunSpec(name=f"{key}-train-s{seed}", label=f"{key}: trained here, then inference",
                            controller=controller, role=role, seed=seed, steps=train + infer, train_steps=train,
                            settings=settings, plant=TRANSFER_PLANT, group="train", **base))
    for test, (offset, change) in TRANSFER_TESTS.items():
        common = dict(base, seed=seed + offset, plant={**TRANSFER_PLANT, **change}, group=test)
        suffix = f"{test}-s{seed}"
        runs += [
            RunSpec(name=f"none-{suffix}", label="no compensation", controller="none", role=Role.OPEN, steps=infer,
                    **common),
            RunSpec(name=f"spgd-{suffix}", label="SPGD (iterating)", controller="spgd", role=Role.SPGD, steps=infer,
                    settings=SPGD_FROM_FOCUS, **common),
            RunSpec(name=f"centroid-{suffix}", label="focus + centroid tilt (classical)", controller="centroid",
                    role=Role.CENTROID, steps=infer, settings=CENTROID, **common),
        ]
        for role, (controller, settings) in TRANSFER_LEARNERS.items():
            key = role.key
            runs.append(RunSpec(name=f"{key}-{suffix}", label=f"{key}: network of seed {seed}, pure inference",
                                controller=controller, role=role, steps=infer, train_steps=0, settings=settings,
                                network_from=f"{key}-train-s{seed}", **common))
    return runs


EXPERIMENTS: dict[str, Experiment] = {
    "fig6": Experiment(
        "fig6", "Tracking task (section 3.1, figure 6): AI two-step, soft vs aggressive, training then inference",
        {"soft": "learns the tracking principle: keeps the spot with training off",
         "aggressive": "fails to learn: turning training off loses the spot; 'saw'-type control"},
        _fig6, multi_seed=False),
    "fig8": Experiment(
        "fig8", "Beam, 5 periodic screens, w = 5 m/s, Cn2 = 1e-15, AI in Zernike space (figure 8)",
        {"ai_train": "0.8", "ai_inference": "0.8 (about the same as training)"}, _fig8),
    "fig9": Experiment(
        "fig9", "Beam, 6 infinite screens, w = 6 m/s, Cn2 = 1e-15, AI in Zernike space (figure 9)",
        {"ai_train": "0.7", "ai_inference": "0.5"}, _fig9),
    "fig10": Experiment(
        "fig10", "Beam, piston/tip-tilt (K = 57), infinite screens, w = 4 m/s: SPGD vs AI, off after 1200 ms "
        "(figure 10)",
        {"a": "training: SPGD and AI soft about equal; off: SPGD falls towards no compensation, AI keeps part",
         "b": "training: AI aggressive a little above SPGD; off: much worse than soft"},
        _fig10),
    "fig11": Experiment(
        "fig11", "Sweep over Cn2 and wind (figure 11): no compensation, SPGD, AI training, AI inference",
        {"ai_train_vs_spgd": "+5..7 %", "ai_inference_vs_spgd": "down to -10 % (worse at 1 m/s)"},
        _fig11, default_workers=2),
    "transfer": Experiment(
        "transfer", "Generalization (beyond the paper): train on one screen realization (figure 10's turbulence), "
        "pure inference on fresh realizations and on a neighbouring Cn2 and wind, beside SPGD and the centroid law",
        {"transfer": "not in the paper: a learned law must hold on screens it was not trained on"},
        _transfer, default_workers=2),
}


def experiment(name: str) -> Experiment:
    """The experiment called ``name``; ExperimentError (one line) otherwise."""
    if name not in EXPERIMENTS:
        raise ExperimentError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)} or all")
    return EXPERIMENTS[name]


AI_SETTINGS_OWNED = ("seed", "algorithm", "train_exchanges", "conditioning")
"""AI settings an experiment sets itself (the run's seed and length, ``--conditioning``): not overridable."""


def check_ai_settings(settings: dict | None) -> dict:
    """``settings`` as AI settings an experiment's AI runs can take: each a field of
    controller.ai.config.AIConfig with a value of its type and range; ExperimentError (one line) otherwise."""
    from typing import Annotated

    from pydantic import TypeAdapter, ValidationError

    from controller.ai.config import AIConfig

    fields = AIConfig.model_fields
    for key, value in (settings or {}).items():
        if key in AI_SETTINGS_OWNED:
            raise ExperimentError(f"AI setting {key!r} is set by the experiment itself (--seed, the run's length, "
                                  f"--conditioning), not by --ai")
        if key not in fields:
            raise ExperimentError(f"unknown AI setting {key!r} (the fields of controller.ai.config.AIConfig)")
        try:
            TypeAdapter(Annotated[fields[key].annotation, fields[key]]).validate_python(value)
        except ValidationError as exc:
            raise ExperimentError(f"AI setting {key}={value!r}: {exc.errors()[0]['msg']}") from None
    return dict(settings or {})


def ai_settings_folder(settings: dict | None) -> str:
    """The results folder's suffix for ``settings``: ``-ai-KEY=VALUE...`` (keys sorted), or ``""``."""
    if not settings:
        return ""
    return "-ai-" + "-".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in sorted(settings.items()))


def runs(name: str, preset: str, seed: int, seeds: int = 1, conditioning: str = "image",
         train_factor: float = 1.0, probes: str = "channels", ai_settings: dict | None = None,
         groups: tuple[str, ...] | None = None) -> list[RunSpec]:
    """The runs of experiment ``name`` on ``preset`` for seeds ``seed .. seed + seeds - 1``.

    ``train_factor`` (beyond the paper) lengthens the training window (AI training, SPGD iterating) by
    that factor and every run by the same number of steps, so the inference window keeps its length:
    node perturbation needs roughly K times the samples of true gradient descent. ``probes = "zernike"``
    (beyond the paper) gives every AI network on the channels :data:`MODAL_PROBES` (the SPGD clone's
    network too, so it stays the AI's network). ``ai_settings`` (:func:`check_ai_settings`) go over the settings
    of every run of a learning controller (controller.registry's ``learns``: the pure AI, the combined mode, the
    probe-regression learner and the SPGD clone). ``groups`` keeps only the runs of those groups (figure 11's
    points, ``fig11_group``; the transfer's conditions): a part of a sweep, in the same folder, so the rest
    resumes it later.
    """
    if preset not in PRESETS:
        raise ExperimentError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if seed < 0:
        raise ExperimentError(f"seed must be >= 0, got {seed}")
    if seeds < 1:
        raise ExperimentError(f"seeds must be >= 1, got {seeds}")
    if conditioning not in CONDITIONINGS:
        raise ExperimentError(f"unknown conditioning {conditioning!r}; choose one of {', '.join(CONDITIONINGS)}")
    if not train_factor >= 1.0:
        raise ExperimentError(f"train factor must be >= 1, got {train_factor}")
    if probes not in PROBES:
        raise ExperimentError(f"unknown probes {probes!r}; choose one of {', '.join(PROBES)}")
    ai_settings = check_ai_settings(ai_settings)
    definition = experiment(name)
    count = seeds if definition.multi_seed else 1
    specs = [spec for s in range(seed, seed + count) for spec in definition.build(preset, s, conditioning)]
    if probes == "zernike":
        specs = [replace(spec, settings={**spec.settings, **MODAL_PROBES})
                 if spec.role in (Role.LEARNER, Role.CLONE) and spec.settings.get("space") == "channels" else spec
                 for spec in specs]
    if ai_settings:
        from controller.registry import controller_info

        specs = [replace(spec, settings={**spec.settings, **ai_settings}) if controller_info(spec.controller).learns
                 else spec for spec in specs]
    if groups:
        known = sorted({spec.group for spec in specs})
        unknown = [g for g in groups if g not in known]
        if unknown:
            raise ExperimentError(f"{name} has no group {unknown[0]!r}; its groups: {', '.join(known)}")
        specs = [spec for spec in specs if spec.group in groups]
    if train_factor == 1.0:
        return specs
    train = max(spec.train_steps or 0 for spec in specs)
    extra = round(train * (train_factor - 1.0))
    return [replace(spec, steps=spec.steps + extra,
                    train_steps=round(spec.train_steps * train_factor) if spec.train_steps else spec.train_steps)
            for spec in specs]
