"""controller.hold.HoldAfter: after N exchanges it holds, from its next APPLY on, exactly the control that APPLY
carried, whatever its inner controller would do next; a pending probe (MEASURE) is still answered first."""

from __future__ import annotations

import numpy as np
import pytest

from controller.base import Action, Controller
from controller.hold import HoldAfter
from protocol.messages import CommandKind, Frame


class Script(Controller):
    """An inner controller whose k-th step returns control [k] as MEASURE on odd k, APPLY on even k."""

    name = "script"

    def start(self) -> Action:
        self.k = 0
        return Action(np.array([0.0]), CommandKind.APPLY)

    def step(self, frame: Frame) -> Action:
        self.k += 1
        self.updates = self.k
        return Action(np.array([float(self.k)]), CommandKind.MEASURE if self.k % 2 else CommandKind.APPLY)


def frame(seq: int) -> Frame:
    return Frame(seq=seq, command_seq=seq, sim_time_s=0.0, metric=0.5, image=np.zeros((2, 2), np.float32),
                 control=np.zeros(1), pixel_pitch_m=1.0)


@pytest.mark.parametrize("after, held", [(0, 0.0), (1, 2.0), (2, 2.0), (3, 4.0), (4, 4.0)])
def test_holds_the_first_apply_at_or_after_n_exchanges(after: int, held: float) -> None:
    hold = HoldAfter(Script(), after)
    out = [hold.start()] + [hold.step(frame(i)) for i in range(1, 12)]
    controls = [float(a.control[0]) for a in out]
    # The inner controller's actions pass through unchanged (its probes too) up to the held APPLY, and that
    # control is sent as APPLY for ever after.
    assert controls == [min(i, held) for i in range(12)]
    assert [a.kind for a in out] == [CommandKind.MEASURE if i < held and i % 2 else CommandKind.APPLY
                                     for i in range(12)]
    assert hold.phase == "hold"
    assert hold.updates == (held if after else 0)


def test_a_negative_count_is_refused() -> None:
    with pytest.raises(ValueError, match="hold_after"):
        HoldAfter(Script(), -1)
