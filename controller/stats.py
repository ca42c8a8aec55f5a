"""Run statistics in bounded memory: metric per phase, loop latency, compute budget.

Long and endless runs must not grow: latencies go into a log-bucketed
histogram (HdrHistogram-style, 1% resolution, exact count/mean/RMS/max); the
metric series is kept exactly for the first 65 536 values and beyond that as
block sums of 256 values.

The run summary (``powerbeam run --json``, ``run_inprocess(...).summary``, the controller
service's summary file): ``exchanges`` (command/frame exchanges), ``updates`` (controller
updates), ``mean_metric``, ``final_metric``, ``mean_metric_second_half`` (metric of frames
measured under APPLY, i.e. the controller's control state; SPGD probe frames are excluded),
``phases`` (list of ``{name, exchanges, mean_metric}``), ``exchanges_per_s``, ``wall_s``,
``rtt_p50_us``, ``rtt_p90_us``, ``rtt_p99_us``, ``rtt_p999_us``, ``rtt_max_us``, ``rtt_mean_us``,
``jitter_us`` (RMS of the RTT), ``compute_p50_us`` ... (frame received -> command published),
``overruns`` (exchanges over ``budget_us``); the service adds ``stale_frames``,
``protocol_errors``, ``resends``, ``frames_missed``, ``duplicate_frames``, ``late_frames``,
``plant_restarts``, ``loop_breaks``, ``controller``, ``scenario``, ``mode``, ``seed`` and, for an
AI run with diagnostics on, ``diagnostics``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.latency import LatencyHistogram, latency_summary

__all__ = ["LatencyHistogram", "PhaseStats", "RunStats", "latency_summary"]

METRIC_BLOCK = 256
EXACT_METRICS = 65_536


@dataclass
class PhaseStats:
    name: str
    exchanges: int = 0
    metric_sum: float = 0.0
    metric_count: int = 0

    @property
    def mean_metric(self) -> float:
        return self.metric_sum / self.metric_count if self.metric_count else float("nan")


@dataclass
class RunStats:
    """Everything the run summary reports, accumulated per exchange in bounded memory.

    The metric statistics count frames measured under APPLY commands only: they are
    the metric of the controller's control state; SPGD's probe frames (J_{t+1/2}) are
    exchanges but not part of the mean.
    """

    phases: dict[str, PhaseStats] = field(default_factory=dict)
    exchanges: int = 0
    metric_count: int = 0
    last_metric: float = float("nan")
    metric_blocks: list[float] = field(default_factory=list)
    """Sums of consecutive blocks of METRIC_BLOCK metric values."""
    exact_metrics: np.ndarray = field(default_factory=lambda: np.zeros(EXACT_METRICS))
    _block_sum: float = 0.0
    _block_n: int = 0
    metric_total: float = 0.0
    rtt: LatencyHistogram = field(default_factory=LatencyHistogram)
    compute: LatencyHistogram = field(default_factory=LatencyHistogram)
    overruns: int = 0
    recent_rtt_ns: np.ndarray = field(default_factory=lambda: np.zeros(100_000, dtype=np.int64))
    """The last 100 000 RTT samples (a ring), for histograms."""

    def add_frame(self, phase: str, metric: float, probe: bool) -> None:
        stats = self.phases.get(phase)
        if stats is None:
            stats = self.phases[phase] = PhaseStats(phase)
        stats.exchanges += 1
        self.exchanges += 1
        if not probe:
            stats.metric_sum += metric
            stats.metric_count += 1
            self.metric_count += 1
            self.metric_total += metric
            self.last_metric = metric
            if self.metric_count <= EXACT_METRICS:
                self.exact_metrics[self.metric_count - 1] = metric
            self._block_sum += metric
            self._block_n += 1
            if self._block_n == METRIC_BLOCK:
                self.metric_blocks.append(self._block_sum)
                self._block_sum, self._block_n = 0.0, 0

    def add_timing(self, rtt_ns: int | None, compute_ns: int, budget_ns: int) -> None:
        if rtt_ns is not None:
            self.recent_rtt_ns[self.rtt.count % self.recent_rtt_ns.size] = rtt_ns
            self.rtt.add(rtt_ns)
        self.compute.add(compute_ns)
        if compute_ns > budget_ns:
            self.overruns += 1

    def recent_rtt_us(self) -> list[float]:
        n = min(self.rtt.count, self.recent_rtt_ns.size)
        return (self.recent_rtt_ns[:n] / 1e3).tolist()

    def mean_second_half(self) -> float:
        """Mean metric over the second half of the run (beyond 65 536 values: from a block boundary)."""
        n = self.metric_count
        if not n:
            return float("nan")
        if n <= EXACT_METRICS:
            return float(self.exact_metrics[n // 2 : n].mean())
        blocks = self.metric_blocks[len(self.metric_blocks) // 2 :]
        return (sum(blocks) + self._block_sum) / (len(blocks) * METRIC_BLOCK + self._block_n)

    def summary(self) -> dict:
        out = {
            "exchanges": self.exchanges,
            "mean_metric": self.metric_total / self.metric_count if self.metric_count else float("nan"),
            "final_metric": self.last_metric,
            "mean_metric_second_half": self.mean_second_half(),
            "overruns": self.overruns,
            "phases": [
                {"name": p.name, "exchanges": p.exchanges, "mean_metric": p.mean_metric}
                for p in self.phases.values()
            ],
        }
        rtt = self.rtt.summary("rtt")
        out.update(rtt)
        out["jitter_us"] = out.pop("rtt_rms_us")
        compute = self.compute.summary("compute")
        compute.pop("compute_rms_us")
        out.update(compute)
        return out
