"""Run statistics: metric per phase, loop latency, compute budget (the run summary)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PhaseStats:
    name: str
    iterations: int = 0
    metric_sum: float = 0.0
    metric_count: int = 0

    @property
    def mean_metric(self) -> float:
        return self.metric_sum / self.metric_count if self.metric_count else float("nan")


def latency_summary(samples_ns: np.ndarray, prefix: str = "rtt") -> dict[str, float]:
    """Percentiles, mean, max and RMS jitter (std) of latency samples, in microseconds."""
    if samples_ns.size == 0:
        keys = ("p50", "p90", "p99", "p999", "max", "mean")
        return {**{f"{prefix}_{k}_us": float("nan") for k in keys}, "jitter_us": float("nan")}
    us = samples_ns / 1e3
    p50, p90, p99, p999 = np.percentile(us, [50, 90, 99, 99.9])
    return {
        f"{prefix}_p50_us": float(p50),
        f"{prefix}_p90_us": float(p90),
        f"{prefix}_p99_us": float(p99),
        f"{prefix}_p999_us": float(p999),
        f"{prefix}_max_us": float(us.max()),
        f"{prefix}_mean_us": float(us.mean()),
        "jitter_us": float(us.std()),
    }


@dataclass
class RunStats:
    """Everything the run summary reports, accumulated per loop iteration.

    The metric statistics count frames measured under APPLY commands only: they are
    the metric of the controller's control state; SPGD's probe frames (J_{t+1/2}) are
    iterations but not part of the mean.
    """

    phases: dict[str, PhaseStats] = field(default_factory=dict)
    metrics: list[float] = field(default_factory=list)
    iterations: int = 0
    rtt_ns: list[int] = field(default_factory=list)
    compute_ns: list[int] = field(default_factory=list)
    overruns: int = 0

    def add_frame(self, phase: str, metric: float, probe: bool) -> None:
        stats = self.phases.get(phase)
        if stats is None:
            stats = self.phases[phase] = PhaseStats(phase)
        stats.iterations += 1
        self.iterations += 1
        if not probe:
            stats.metric_sum += metric
            stats.metric_count += 1
            self.metrics.append(metric)

    def add_timing(self, rtt_ns: int | None, compute_ns: int, budget_ns: int) -> None:
        if rtt_ns is not None:
            self.rtt_ns.append(rtt_ns)
        self.compute_ns.append(compute_ns)
        if compute_ns > budget_ns:
            self.overruns += 1

    def summary(self) -> dict:
        metrics = np.asarray(self.metrics)
        half = metrics[metrics.size // 2 :]
        out = {
            "iterations": self.iterations,
            "mean_metric": float(metrics.mean()) if metrics.size else float("nan"),
            "final_metric": float(metrics[-1]) if metrics.size else float("nan"),
            "mean_metric_second_half": float(half.mean()) if half.size else float("nan"),
            "overruns": self.overruns,
            "phases": [
                {"name": p.name, "iterations": p.iterations, "mean_metric": p.mean_metric}
                for p in self.phases.values()
            ],
        }
        out.update(latency_summary(np.asarray(self.rtt_ns, dtype=np.float64)))
        compute = latency_summary(np.asarray(self.compute_ns, dtype=np.float64), "compute")
        compute.pop("jitter_us")
        out.update(compute)
        return out
