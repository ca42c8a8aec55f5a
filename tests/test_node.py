"""protocol.node.RateMeter: events per second between two readings, by its definition on a clock the test sets."""

from __future__ import annotations

import pytest

from protocol import node


def test_rate_is_the_count_difference_over_the_time_between_readings(monkeypatch) -> None:
    now = [100.0]
    monkeypatch.setattr(node.time, "monotonic", lambda: now[0])
    meter = node.RateMeter()
    now[0] = 100.5
    assert meter.update(500) == pytest.approx(1000.0)
    now[0] = 102.5
    assert meter.update(800) == pytest.approx(150.0)  # 300 more in 2 s: from the last reading, not the first
    assert meter.update(900) == pytest.approx(150.0), "no time passed: the last rate stands (no division by 0)"
    now[0] = 103.5
    assert meter.update(900) == 0.0 and meter.rate == 0.0
