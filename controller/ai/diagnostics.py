"""What the AI controller's output depends on, measured on live frames (issue: the image path).

The paper's claim (sections 1.4, 3.2) is that the trained network maps PVA images to
controls. Whether it does is measurable while it runs, without changing the run: every
``every`` steps, with the inputs, GRU state and weights of that step's inference, the
network is evaluated on a few variants of the live image (:meth:`ControlNetwork.variants`:
no state advanced, no statistic observed, no random number drawn), so a run with
diagnostics gives the same commands bit for bit as one without.

Quantities (controller coordinates; "own output" o = U - u_{t-1} for the increment output, U otherwise):

- **image sensitivity** (rad RMS of Zernike tilt per pixel of spot shift; on the tracking rig,
  scene units per pixel): the live image
  shifted by +-``shift_px`` pixels along x and along y; the central difference of the
  output, mapped to the rig's tilt (Zernike space: coefficients 1, 2; channels: the
  least-squares Zernike tilt of the command change). ``tilt_gain`` is the correcting part
  -(G_xx + G_yy) / 2 (positive when a spot displaced by +1 px makes the network tilt it back);
  the reference is the tilt that moves the spot by one pixel, k R p / (2 L) (0.277 rad/px on
  the fast beam; one pixel pitch on the tracking rig): a network that corrects a displacement fully in one step has
  ``tilt_gain / reference`` = 1, an integrating law with gain g per step has g.
- **image share**: the share of the own output's variance that the image explains, per
  phase: o(I_t) = o(I_ref) + d_t with I_ref the first sampled image of the run and the
  same state and scalars; share = Var(d) / (Var(d) + Var(o(I_ref))). 0: the output is the
  same whatever the image; 1: nothing but the image moves it.
- **dead features**: CNN features (before any standardization) constant over the last
  ``feature_window`` samples (range < 1e-6, or < 1e-3 of the widest feature's range), and
  the median relative variation (std / mean |f|) of the live ones.
- **bias share** of an update: the change of the window's outputs caused by the output
  layer's bias over the whole change, |db| / (|db| + |dU - db|) (1: the update is a pure
  offset, i.e. SPGD on the bias; 0: all through the weights).
- **probe statistics**: mean |dJ| of the probes against the section 2.1 rule
  dJ ~ 0.01 (1 - J), and the fraction of probes that lowered J.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from controller.ai.loopgain import TiltResponse, shifted_images
from controller.space import ControlSpace
from protocol.messages import RigDescription

PHASES = ("train", "inference")


class _Moments:
    """Running sums for a variance over samples (vectors: summed over components)."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | float = 0.0
        self.sum_sq = 0.0

    def add(self, v: np.ndarray) -> None:
        self.n += 1
        self.sum = self.sum + v
        self.sum_sq += float(np.dot(v, v))

    def variance(self) -> float:
        if self.n < 2:
            return 0.0
        mean = np.asarray(self.sum) / self.n
        return max(self.sum_sq / self.n - float(np.dot(mean, mean)), 0.0)


class Diagnostics:
    """Samples the network's dependence on its inputs during a run (module docstring)."""

    def __init__(
        self, network, space: ControlSpace, description: RigDescription, every: int, *,
        shift_px: int = 2, feature_window: int = 32, output_map: np.ndarray | None = None,
    ) -> None:
        self.network = network
        self.every = every
        self.shift = shift_px
        self._response = TiltResponse(space, description, shift_px)
        self.reference_gain = self._response.reference_gain
        self._increment = network.spec.output == "increment"
        self._k = network.spec.num_outputs
        self._output_map = output_map
        """(K_out, D): the network's outputs as changes of the control coordinates (None: they are)."""
        self.feature_window = feature_window
        self.reset()

    def reset(self) -> None:
        """A new run: empty series, no reference image."""
        self.steps = 0
        self.reference: torch.Tensor | None = None
        self.series: dict[str, list[float]] = {k: [] for k in (
            "step", "training", "image_sensitivity", "tilt_gain", "tilt_gain_ratio", "image_effect",
            "dead_features", "feature_variation")}
        self.update_series: dict[str, list[float]] = {"step": [], "bias_share": []}
        self._features: list[np.ndarray] = []
        self._own = {p: _Moments() for p in PHASES}
        self._ref = {p: _Moments() for p in PHASES}
        self._diff = {p: _Moments() for p in PHASES}
        self._probes = {p: {"n": 0, "abs_dj": 0.0, "rule": 0.0, "lowered": 0} for p in PHASES}
        self._last: dict[str, float] = {}

    # --- per step -------------------------------------------------------------------------------

    def due(self) -> bool:
        """Count a step; True when this one is sampled."""
        self.steps += 1
        return self.every > 0 and (self.steps - 1) % self.every == 0

    def _shifted(self, image: torch.Tensor) -> torch.Tensor:
        """[I, I moved +s/-s pixels along x, +s/-s along y (controller.ai.loopgain), I_ref]."""
        return torch.cat((shifted_images(image, self.shift), self.reference))

    def sample(self, image: torch.Tensor, extra: torch.Tensor, state: torch.Tensor, training: bool,
               scale: float = 1.0) -> None:
        """Measure on the step's loaded inputs (call before the inference that uses them); ``scale`` is the
        controller's step per unit of output (the probe-regression learner's), so the tilt gain is the step's."""
        if self.reference is None:
            self.reference = image.detach().clone()
        images = self._shifted(image)
        outputs, raw = self.network.variants(images, extra.expand(images.shape[0], -1), state)
        u = outputs.to("cpu", torch.float64).numpy()
        base = extra[0, 1 : 1 + self._k].to("cpu", torch.float64).numpy() if self._increment else 0.0
        own, own_ref = u[0] - base, u[5] - base
        phase = PHASES[0] if training else PHASES[1]
        self._own[phase].add(own)
        self._ref[phase].add(own_ref)
        self._diff[phase].add(own - own_ref)
        steps = u if self._output_map is None else u @ self._output_map
        tilt_gain, image_sensitivity, ratio = self._response.gain(scale * steps)
        self._features.append(raw[0].to("cpu", torch.float64).numpy())
        if len(self._features) > self.feature_window:
            self._features.pop(0)
        dead, variation = self._feature_health()
        effect = float(np.linalg.norm(own - own_ref) / (np.linalg.norm(own) + 1e-12))
        s = self.series
        for key, value in (("step", self.steps - 1), ("training", float(training)),
                           ("image_sensitivity", image_sensitivity), ("tilt_gain", tilt_gain),
                           ("tilt_gain_ratio", ratio), ("image_effect", effect), ("dead_features", dead),
                           ("feature_variation", variation)):
            s[key].append(float(value))
        self._last = {"image_sensitivity": image_sensitivity, "tilt_gain": tilt_gain, "tilt_gain_ratio": ratio,
                      "dead_features": float(dead), "feature_variation": variation,
                      "image_share": self.image_share(phase)}

    def _feature_health(self) -> tuple[int, float]:
        f = np.asarray(self._features)
        if f.shape[0] < 2:
            return 0, float("nan")
        spread = f.max(axis=0) - f.min(axis=0)
        dead = (spread < 1e-6) | (spread < 1e-3 * spread.max())
        live = ~dead
        if not live.any():
            return int(dead.sum()), 0.0
        rel = f[:, live].std(axis=0) / (np.abs(f[:, live]).mean(axis=0) + 1e-12)
        return int(dead.sum()), float(np.median(rel))

    def probe(self, metric: float, d_metric: float, training: bool = True) -> None:
        """One probe's increment dJ at metric J."""
        p = self._probes[PHASES[0] if training else PHASES[1]]
        p["n"] += 1
        p["abs_dj"] += abs(d_metric)
        p["rule"] += 0.01 * max(1.0 - metric, 0.0)
        p["lowered"] += int(d_metric < 0)

    def update(self, before: torch.Tensor, after: torch.Tensor, bias_change: torch.Tensor | None) -> None:
        """One weight update's effect on the window's outputs (N_ws, K), and the output bias change."""
        total = (after - before).to("cpu", torch.float64)
        if bias_change is None:
            share = 0.0
        else:
            db = bias_change.to("cpu", torch.float64).expand_as(total)
            nb = float(db.norm())
            share = nb / (nb + float((total - db).norm()) + 1e-30)
        self.update_series["step"].append(float(self.steps))
        self.update_series["bias_share"].append(share)
        self._last["bias_share"] = share

    # --- results ---------------------------------------------------------------------------------

    def image_share(self, phase: str) -> float:
        d, r = self._diff[phase].variance(), self._ref[phase].variance()
        return d / (d + r) if d + r > 0 else 0.0

    def latest(self) -> dict[str, float]:
        """The last sampled values (for status replies)."""
        return dict(self._last)

    def summary(self) -> dict:
        """Per phase: mean sensitivity, tilt gain (and its ratio to the reference), image share,
        dead features, bias share, probe statistics."""
        s = {k: np.asarray(v) for k, v in self.series.items()}
        out: dict = {"reference_tilt_gain": self.reference_gain, "shift_px": self.shift, "every": self.every,
                     "samples": int(s["step"].size)}
        upd = {k: np.asarray(v) for k, v in self.update_series.items()}
        for code, phase in ((1.0, "train"), (0.0, "inference")):
            mask = s["training"] == code
            if not mask.any():
                continue

            def mean(key: str, mask=mask) -> float:
                v = s[key][mask]
                v = v[np.isfinite(v)]
                return float(np.mean(v)) if v.size else float("nan")

            entry = {
                "samples": int(mask.sum()),
                "image_sensitivity": mean("image_sensitivity"),
                "tilt_gain": mean("tilt_gain"),
                "tilt_gain_ratio": mean("tilt_gain_ratio"),
                "image_share": self.image_share(phase),
                "dead_features": mean("dead_features"),
                "feature_variation": mean("feature_variation"),
                "features": int(self._features[-1].size) if self._features else 0,
            }
            if phase == "train" and upd["bias_share"].size:
                entry["bias_share"] = float(np.mean(upd["bias_share"]))
                entry["updates_sampled"] = int(upd["bias_share"].size)
            p = self._probes[phase]
            if p["n"]:
                entry["probe_abs_dj"] = p["abs_dj"] / p["n"]
                entry["probe_rule_ratio"] = p["abs_dj"] / p["rule"] if p["rule"] > 0 else float("nan")
                entry["probe_lowered_fraction"] = p["lowered"] / p["n"]
            out[phase] = entry
        return out

    def report(self) -> dict:
        """Summary plus the sampled series (JSON-able: NaN, e.g. a ratio without a reference, becomes None)."""
        return _json_safe({"summary": self.summary(), "series": self.series, "updates": self.update_series})


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
