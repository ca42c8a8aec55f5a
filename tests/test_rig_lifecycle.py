"""The Rig lifecycle (plant/rig.py) with a fault-injecting dummy rig, as hardware-interface tests do it:
a hook that raises puts the rig in FAULT, and shutdown() still runs the deactivate hook (the laser off)."""

from __future__ import annotations

import numpy as np
import pytest

from plant.rig import Measurement, Rig, RigError, RigState
from protocol.messages import ChannelSpec, CommandKind, ImageSpec, RigDescription, TimingMode


class FaultyRig(Rig):
    """Counts hook calls; ``fail`` names the hook that raises (once set)."""

    def __init__(self, fail: str | None = None) -> None:
        super().__init__()
        self.fail = fail
        self.calls: list[str] = []
        self.laser_on = False

    def describe(self) -> RigDescription:
        return RigDescription(rig="faulty", scenario="test", channels=(ChannelSpec("c0", "rad", -1.0, 1.0),),
                              image=ImageSpec(2, 2, 1e-3, 0.0, 0.0), time_step_s=1e-3,
                              timing_mode=TimingMode.LOCKSTEP)

    def _hook(self, name: str) -> None:
        self.calls.append(name)
        if self.fail == name:
            raise OSError(f"{name} failed")

    def _on_configure(self) -> None:
        self._hook("configure")

    def _on_activate(self) -> None:
        self._hook("activate")
        self.laser_on = True

    def _on_deactivate(self) -> None:
        self._hook("deactivate")
        self.laser_on = False

    def _on_shutdown(self) -> None:
        self._hook("shutdown")

    def _on_apply(self, control: np.ndarray, kind: CommandKind) -> None:
        self._hook("apply")

    def _on_read(self) -> Measurement:
        self._hook("read")
        return Measurement(0.0, 0.5, np.zeros((2, 2), np.float32), np.zeros(1))


def _active(fail: str | None = None) -> FaultyRig:
    rig = FaultyRig(fail)
    rig.configure()
    rig.activate()
    return rig


def test_normal_lifecycle_and_order_errors():
    rig = FaultyRig()
    assert rig.describe().num_channels == 1
    with pytest.raises(RigError, match="needs state active"):
        rig.read()
    with pytest.raises(RigError, match="needs state inactive"):
        rig.activate()
    rig.configure()
    rig.activate()
    rig.apply_command(np.zeros(1))
    assert rig.read().metric == 0.5 and rig.laser_on
    rig.shutdown()
    assert rig.state is RigState.FINALIZED and not rig.laser_on
    assert rig.calls == ["configure", "activate", "apply", "read", "deactivate", "shutdown"]
    rig.shutdown()  # idempotent: nothing runs twice
    assert rig.calls.count("shutdown") == 1


@pytest.mark.parametrize("hook", ["apply", "read"])
def test_a_raising_hook_faults_and_shutdown_still_switches_the_laser_off(hook):
    rig = _active(fail=hook)
    with pytest.raises(RigError, match=f"OSError: {hook} failed"):
        rig.apply_command(np.zeros(1)) if hook == "apply" else rig.read()
    assert rig.state is RigState.FAULT and rig.laser_on
    with pytest.raises(RigError, match="needs state active"):  # no command reaches a faulted rig
        rig.apply_command(np.zeros(1))
    rig.shutdown()
    assert rig.state is RigState.FINALIZED and not rig.laser_on
    assert rig.calls[-2:] == ["deactivate", "shutdown"]


def test_a_failing_deactivation_after_a_fault_is_raised_after_finalizing():
    rig = _active(fail="read")
    with pytest.raises(RigError):
        rig.read()
    rig.fail = "deactivate"
    with pytest.raises(RigError, match="deactivation after a fault failed"):
        rig.shutdown()
    assert rig.state is RigState.FINALIZED and rig.calls[-2:] == ["deactivate", "shutdown"]


def test_an_exception_inside_the_context_manager_switches_the_laser_off():
    with pytest.raises(ValueError), FaultyRig() as rig:
        assert rig.laser_on
        raise ValueError("the user's code failed")
    assert not rig.laser_on and rig.state is RigState.FINALIZED


def test_a_failing_configure_faults_without_activating():
    rig = FaultyRig(fail="configure")
    with pytest.raises(RigError, match="configure failed"):
        rig.configure()
    assert rig.state is RigState.FAULT and not rig.laser_on
    rig.shutdown()
    assert rig.state is RigState.FINALIZED


# The table in plant/rig.py's docstring: per state, which lifecycle and control calls are legal.
CALLS = {
    "configure": lambda r: r.configure(),
    "activate": lambda r: r.activate(),
    "apply_command": lambda r: r.apply_command(np.zeros(1)),
    "read": lambda r: r.read(),
}
LEGAL = {
    RigState.UNCONFIGURED: {"configure"},
    RigState.INACTIVE: {"activate"},
    RigState.ACTIVE: {"apply_command", "read"},
    RigState.FAULT: set(),
    RigState.FINALIZED: set(),
}


def _in_state(state: RigState) -> FaultyRig:
    if state is RigState.UNCONFIGURED:
        return FaultyRig()
    if state is RigState.INACTIVE:
        rig = FaultyRig()
        rig.configure()
        return rig
    if state is RigState.FAULT:
        rig = _active("read")
        with pytest.raises(RigError):
            rig.read()
        rig.fail = None
        return rig
    rig = _active()
    if state is RigState.FINALIZED:
        rig.shutdown()
    return rig


@pytest.mark.parametrize("state", list(LEGAL), ids=lambda s: s.value)
@pytest.mark.parametrize("call", sorted(CALLS))
def test_the_state_table_of_the_rig_docstring(state: RigState, call: str) -> None:
    rig = _in_state(state)
    assert rig.state is state
    if call in LEGAL[state]:
        CALLS[call](rig)
    else:
        with pytest.raises(RigError, match=f"{call}\\(\\) needs state"):
            CALLS[call](rig)
        assert rig.state is state  # an illegal call changes nothing
    rig.describe()  # legal in every state for a rig that knows itself
    rig.deactivate()  # a no-op outside ACTIVE, never an error
    rig.shutdown()
    assert rig.state is RigState.FINALIZED and not rig.laser_on
