"""Latency statistics: a bounded log-bucketed histogram, and exact summaries of sample arrays."""

from __future__ import annotations

import math

import numpy as np


class LatencyHistogram:
    """Latencies from 100 ns to 100 s in buckets 1% wide; exact count, mean, RMS deviation and max."""

    RATIO = 1.01
    FLOOR_NS = 100.0

    def __init__(self) -> None:
        self._log_ratio = math.log(self.RATIO)
        self.buckets = np.zeros(int(math.log(1e11 / self.FLOOR_NS) / self._log_ratio) + 2, dtype=np.int64)
        self.count = 0
        self.total = 0.0
        self.total_sq = 0.0
        self.max = 0.0

    def add(self, ns: float) -> None:
        i = int(math.log(ns / self.FLOOR_NS) / self._log_ratio) + 1 if ns > self.FLOOR_NS else 0
        self.buckets[min(i, self.buckets.size - 1)] += 1
        self.count += 1
        self.total += ns
        self.total_sq += ns * ns
        if ns > self.max:
            self.max = ns

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100), at the geometric centre of its bucket, in ns."""
        if not self.count:
            return float("nan")
        rank = max(1, math.ceil(q / 100 * self.count))
        i = int(np.searchsorted(np.cumsum(self.buckets), rank))
        if i == 0:
            return self.FLOOR_NS
        return min(self.FLOOR_NS * self.RATIO ** (i - 0.5), self.max)

    def summary(self, prefix: str) -> dict[str, float]:
        if not self.count:
            keys = ("p50", "p90", "p99", "p999", "max", "mean")
            return {**{f"{prefix}_{k}_us": float("nan") for k in keys}, f"{prefix}_rms_us": float("nan")}
        mean = self.total / self.count
        var = max(self.total_sq / self.count - mean * mean, 0.0)
        out = {f"{prefix}_p{name}_us": self.percentile(q) / 1e3
               for name, q in (("50", 50), ("90", 90), ("99", 99), ("999", 99.9))}
        out.update({f"{prefix}_max_us": self.max / 1e3, f"{prefix}_mean_us": mean / 1e3,
                    f"{prefix}_rms_us": math.sqrt(var) / 1e3})
        return out


def latency_summary(samples_ns: np.ndarray, prefix: str = "rtt") -> dict[str, float]:
    """Exact percentiles, mean, max and RMS jitter (std) of a sample array, in microseconds."""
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


class StageClock:
    """Mean time per exchange of each stage of a loop (the stages run one after another, so their means add up).

    A loop stamps ``perf_counter_ns()`` at the start and after each stage and hands the stamps to
    :meth:`add` once per exchange: len(stamps) == len(stages) + 1. Bounded memory, ~0.2 us per exchange.
    """

    def __init__(self, stages: tuple[str, ...]) -> None:
        self.stages = stages
        self.totals = [0] * len(stages)
        self.count = 0

    def add(self, stamps: tuple[int, ...]) -> None:
        totals = self.totals
        for i in range(len(totals)):
            totals[i] += stamps[i + 1] - stamps[i]
        self.count += 1

    def summary(self) -> dict[str, float]:
        """Mean microseconds per stage (empty before the first exchange)."""
        if not self.count:
            return {}
        return {name: total / self.count / 1e3 for name, total in zip(self.stages, self.totals, strict=True)}
