"""How a loop waits for its samples (protocol.session.WaitConfig): block, spin first, CPU affinity."""

from __future__ import annotations

import os
import time

import pytest

from protocol.session import TransportConfigError, WaitConfig


class FakeHandler:
    """A FifoChannel stand-in: ``try_recv`` yields a sample after ``ready_after`` polls, ``recv`` always one."""

    def __init__(self, ready_after: int | None) -> None:
        self.ready_after, self.polls, self.blocked = ready_after, 0, 0

    def try_recv(self):
        self.polls += 1
        return "spun" if self.ready_after is not None and self.polls >= self.ready_after else None

    def recv(self):
        self.blocked += 1
        return "blocked"


def test_block_is_the_handlers_own_recv() -> None:
    handler = FakeHandler(ready_after=1)
    assert WaitConfig().receiver(handler)() == "blocked" and handler.polls == 0


def test_spin_takes_a_sample_that_arrives_while_spinning() -> None:
    handler = FakeHandler(ready_after=5)
    assert WaitConfig(spin_us=1e6).receiver(handler)() == "spun"
    assert handler.polls == 5 and handler.blocked == 0


def test_spin_blocks_after_its_time() -> None:
    handler = FakeHandler(ready_after=None)
    t0 = time.perf_counter()
    assert WaitConfig(spin_us=2000).receiver(handler)() == "blocked"
    assert time.perf_counter() - t0 >= 0.002 and handler.polls > 1 and handler.blocked == 1


def test_affinity_pins_and_refuses_a_cpu_that_is_not_there() -> None:
    before = os.sched_getaffinity(0)
    try:
        first = min(before)
        WaitConfig(cpus=(first,)).apply_affinity()
        assert os.sched_getaffinity(0) == {first}
    finally:
        os.sched_setaffinity(0, before)
    with pytest.raises(TransportConfigError, match="cannot pin the process to CPUs"):
        WaitConfig(cpus=(4096,)).apply_affinity()
    assert os.sched_getaffinity(0) == before
    assert WaitConfig(spin_us=50, cpus=(0, 1)).describe() == "spin 50 us, then block, pinned to CPUs [0, 1]"
