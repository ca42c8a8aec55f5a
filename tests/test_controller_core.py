"""The controller's I/O-free core: matching frames to commands (stale frames) and the frame accounting
(missed, duplicate, late frames, plant restarts) that its status counters report; and which queued frame
the free-running service acts on."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from controller.core import ControllerCore, FrameAccounting
from controller.registry import build_controller
from controller.service import frame_bytes, newest_sample
from plant.scenarios import make_rig
from protocol.messages import Frame, FrameFlag


def _frame(seq: int, command_seq: int, k: int, metric: float = 0.5, flags: int = 0) -> Frame:
    return Frame(seq=seq, command_seq=command_seq, sim_time_s=0.0, metric=metric,
                 image=np.zeros((4, 4), np.float32), control=np.zeros(k), pixel_pitch_m=1e-3, flags=flags)


def test_a_frame_that_does_not_answer_the_last_command_is_stale_and_changes_nothing() -> None:
    desc = make_rig("tracking").describe()
    core = ControllerCore(build_controller("spgd", desc, seed=1), desc)
    first = core.start(clock=lambda: 0)
    second = core.on_frame(_frame(1, first.seq, desc.num_channels), clock=lambda: 0)
    assert second.seq == 2 and second.frame_seq == 1 and core.stats.exchanges == 1
    # A late answer to the first command (or one from another controller's command) is stale.
    assert core.on_frame(_frame(2, first.seq, desc.num_channels), clock=lambda: 0) is None
    assert core.on_frame(_frame(3, 7, desc.num_channels), clock=lambda: 0) is None
    assert core.stale_frames == 2 and core.command_seq == 2 and core.stats.exchanges == 1
    assert core.last_command is second
    third = core.on_frame(_frame(4, second.seq, desc.num_channels), clock=lambda: 0)
    assert third.seq == 3 and third.frame_seq == 4 and core.stats.exchanges == 2


def test_a_frame_measured_in_the_safe_state_resends_the_command_and_teaches_nothing() -> None:
    """A free-running plant in its safe state answers the last command with frames of the safe command: the
    controller must not step on them (an SPGD pair built from one is a false gradient) but send its command
    again under a new number, which takes the plant out of the safe state. The commands that follow are the
    ones a run without the safe frames issues."""
    desc = make_rig("tracking").describe()
    k, metrics = desc.num_channels, [0.4, 0.45, 0.5, 0.42, 0.61, 0.58, 0.7, 0.66]

    def run(safe_after: int | None) -> tuple[list, ControllerCore]:
        core = ControllerCore(build_controller("spgd", desc, seed=3), desc)
        command, sent, frame_seq = core.start(clock=lambda: 0), [], 0
        for i, metric in enumerate(metrics):
            if i == safe_after:
                frame_seq += 1
                resent = core.on_frame(_frame(frame_seq, command.seq, k, 0.01, int(FrameFlag.SAFE_STATE)),
                                       clock=lambda: 0)
                assert resent.seq == command.seq + 1 and resent.frame_seq == frame_seq
                assert np.array_equal(resent.control, command.control) and resent.kind == command.kind
                command = resent
            frame_seq += 1
            command = core.on_frame(_frame(frame_seq, command.seq, k, metric), clock=lambda: 0)
            sent.append((command.control.tobytes(), command.kind))
        return sent, core

    plain, plain_core = run(None)
    for safe_after in (2, 3):  # after an APPLY and after a probe (MEASURE)
        with_safe, core = run(safe_after)
        assert with_safe == plain
        assert core.safe_frames == 1 and core.stats.exchanges == plain_core.stats.exchanges == len(metrics)
        assert core.controller.updates == plain_core.controller.updates and core.command_seq == len(metrics) + 2


def test_gaps_count_as_missed_unless_skipped_as_stale() -> None:
    acc = FrameAccounting()
    for seq in (1, 2, 3, 6, 7):  # 4 and 5 never arrived
        acc.observe(seq, 0, 0, 10)
    assert (acc.missed, acc.duplicates, acc.restarts) == (2, 0, 0)
    acc.observe(11, 0, 0, 10, skipped=3)  # 8, 9, 10 were received and skipped in free run
    assert acc.missed == 2
    acc.observe(15, 0, 0, 10, skipped=1)  # 12, 13, 14: one skipped, two lost
    assert acc.missed == 4


def test_a_repeated_frame_is_a_duplicate_and_a_smaller_number_a_restart() -> None:
    acc = FrameAccounting()
    for seq in (1, 2, 3, 3):  # the plant answered a resent command with its last frame
        acc.observe(seq, 0, 0, 10)
    assert (acc.missed, acc.duplicates, acc.restarts) == (0, 1, 0)
    for seq in (1, 2, 3, 4):  # a new plant numbers from 1 again: one restart, nothing missed
        acc.observe(seq, 0, 0, 10)
    assert (acc.missed, acc.duplicates, acc.restarts) == (0, 1, 1)


def test_a_frame_older_than_the_budget_on_arrival_is_late() -> None:
    acc = FrameAccounting()
    acc.observe(1, publish_time_ns=1_000, now_ns=1_500, budget_ns=500)
    acc.observe(2, publish_time_ns=1_000, now_ns=1_501, budget_ns=500)
    assert acc.late == 1


class _Payload:
    """A Zenoh payload stand-in that counts its copies."""

    copies = 0

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        _Payload.copies += 1
        return self.data


class _Queue:
    def __init__(self, *payloads: bytes, heads: bool = False) -> None:
        self.samples = [SimpleNamespace(payload=_Payload(p), attachment=_Payload(b"head:" + p) if heads else None)
                        for p in payloads]

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


def _newest(queue: _Queue, wake: bytes, uses_image: bool = True):
    sample, queued = newest_sample(queue, wake)
    return (None if sample is None else frame_bytes(sample, uses_image)), queued


def test_free_run_acts_on_the_newest_queued_frame_and_copies_only_it() -> None:
    wake = b"wake"
    _Payload.copies = 0
    assert _newest(_Queue(b"frame2", wake, b"frame3"), wake) == ((None, b"frame3"), 2)
    assert _Payload.copies == 2  # the token's check and the newest frame: frame2 is never copied
    assert _newest(_Queue(b"frame2", b"wak!"), wake) == ((None, b"wak!"), 2)  # as long as the token
    assert _newest(_Queue(wake), wake) == (None, 0)
    assert _newest(_Queue(), wake) == (None, 0)


def test_a_controller_that_reads_no_pixels_reads_the_head_and_copies_no_payload() -> None:
    wake = b"wake"
    _Payload.copies = 0
    # a frame with a head is never taken for the token, even at the token's length, nor its payload read
    assert _newest(_Queue(b"frame2", b"wake", heads=True), wake, uses_image=False) == ((b"head:wake", b""), 2)
    assert _Payload.copies == 1  # the newest head only
    assert _newest(_Queue(b"frame2", heads=True), wake, uses_image=True) == ((None, b"frame2"), 1)
    assert _newest(_Queue(b"frame2"), wake, uses_image=False) == ((None, b"frame2"), 1)  # no head sent
