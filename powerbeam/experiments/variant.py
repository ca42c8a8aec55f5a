"""An experiment's variant: which preset and seeds, and what goes beyond the paper, as one typed object.

A :class:`Variant` travels whole from the CLI (``powerbeam experiment``) through :func:`run_experiment
<powerbeam.experiments.experiment.run_experiment>` and :func:`estimate <powerbeam.experiments.estimate.estimate>`
to the summary: it names the runs (:meth:`Variant.runs`, definitions.runs) and the results folder
(:meth:`Variant.directory`), and its fields are the summary's.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from powerbeam.experiments.definitions import ai_settings_folder, runs
from powerbeam.experiments.spec import RunSpec


class Variant(BaseModel):
    """The preset, the seeds ``seed .. seed + seeds - 1`` and the changes beyond the paper of one sweep.

    The values are checked where the runs are made (definitions.runs: unknown presets, conditionings, probes
    and AI settings are an ExperimentError before any run starts).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: str = "fast"
    seed: int = 1
    seeds: int = 1
    conditioning: str = "image"
    """``image`` (the default, section 2.2's network conditioned on the image) or ``paper-literal``."""
    train_factor: float = 1.0
    """Beyond the paper: the training window lengthened by this factor, the inference window kept."""
    probes: str = "channels"
    """Beyond the paper: ``zernike`` probes the AI on the channels in the 14 Zernike modes."""
    ai_settings: dict = Field(default_factory=dict)
    """Beyond the paper: AI settings over every learning run's."""
    groups: tuple[str, ...] | None = None
    """Only the runs of these groups (a part of a sweep; the rest resumes into the same folder)."""

    def runs(self, name: str) -> list[RunSpec]:
        """The runs of experiment ``name`` for this variant."""
        return runs(name, self.preset, self.seed, self.seeds, self.conditioning, self.train_factor, self.probes,
                    self.ai_settings, self.groups)

    def directory(self, out: Path, name: str) -> Path:
        """``<out>/<preset>/<experiment>``; ``<preset>-paper-literal`` for that conditioning, ``<preset>-train<F>x``
        for a longer training, ``<preset>-zernike-probes`` for modal probes on the channels, ``<preset>-ai-KEY=VALUE``
        for AI settings (definitions.ai_settings_folder)."""
        folder = self.preset if self.conditioning == "image" else f"{self.preset}-{self.conditioning}"
        if self.train_factor != 1.0:
            folder += f"-train{self.train_factor:g}x"
        if self.probes != "channels":
            folder += f"-{self.probes}-probes"
        return Path(out) / (folder + ai_settings_folder(self.ai_settings)) / name

    def summary(self) -> dict:
        """The variant's fields as an experiment summary records them."""
        return {"preset": self.preset, "seed": self.seed, "conditioning": self.conditioning,
                "train_factor": self.train_factor, "probes": self.probes, "ai_settings": dict(self.ai_settings)}
