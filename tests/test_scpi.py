"""The SCPI layer (plant/drivers/scpi.py): profiles, the wire format on pyvisa-sim devices, and the fake
instrument on loopback TCP through pyvisa-py (acknowledgement, errors, stall, drop, TCP_NODELAY)."""

from __future__ import annotations

import socket
import textwrap

import numpy as np
import pytest

from plant.drivers.scpi import ActuatorInstrument, InstrumentError, LaserInstrument, load_profile, parse_error
from plant.rig import RigError
from powerbeam.fakes.instrument import FakeInstrument, Fault

pyvisa = pytest.importorskip("pyvisa", reason="pyvisa missing: scripts/install.sh --test")
pytest.importorskip("pyvisa_py", reason="pyvisa-py missing: scripts/install.sh --test")

FAST = {"connection": {"timeout_s": 0.3}}


# --- profiles ---------------------------------------------------------------------------------------


def test_default_profile_is_the_documented_command_set() -> None:
    p = load_profile()
    assert (p.common.identify, p.common.error_query, p.common.ack_query, p.common.ack_reply) == (
        "*IDN?", "SYST:ERR?", "*OPC?", "1")
    assert p.actuator.write_all.format(values="1,2") == "SOUR:VOLT:ALL 1,2"
    assert (p.actuator.read_all, p.actuator.output_on, p.actuator.output_off, p.actuator.output_query) == (
        "SOUR:VOLT:ALL?", "OUTP ON", "OUTP OFF", "OUTP?")
    assert (p.laser.emission_on, p.laser.emission_off, p.laser.status_query, p.laser.emission_bit) == (
        "EMON", "EMOFF", "STA?", 0)


def test_a_profile_file_is_merged_over_the_default(tmp_path) -> None:
    path = tmp_path / "vendor.toml"
    path.write_text('[laser]\nemission_on = "LASER ON"\nemission_bit = 2\n[connection]\ntimeout_s = 0.25\n')
    p = load_profile(path)
    assert (p.laser.emission_on, p.laser.emission_bit, p.connection.timeout_s) == ("LASER ON", 2, 0.25)
    assert p.laser.emission_off == "EMOFF" and p.source == str(path)  # the rest stays the default's


@pytest.mark.parametrize(("text", "message"), [
    ("[laser]\ncolour = 1\n", "laser.colour: Extra inputs are not permitted"),
    ("[connection]\ntimeout_s = -1\n", "connection.timeout_s"),
    ("[laser\n", "SCPI profile"),
])
def test_a_bad_profile_is_one_line(tmp_path, text, message) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(RigError, match=message.replace(".", r"\.")) as err:
        load_profile(path)
    assert "\n" not in str(err.value)


def test_error_queue_replies_parse() -> None:
    assert parse_error('0,"No error"') == (0, "No error")
    assert parse_error('-222,"Data out of range"') == (-222, "Data out of range")
    assert parse_error("+0") == (0, "")
    with pytest.raises(ValueError):
        parse_error("ERROR")


# --- the wire format, against pyvisa-sim devices (exact dialogues) ---------------------------------------


SIM = textwrap.dedent("""\
    spec: "1.1"
    devices:
      dac:
        eom:
          TCPIP SOCKET: {q: "\\n", r: "\\n"}
          ASRL INSTR: {q: "\\n", r: "\\n"}
        error:
          error_queue:
            - {q: "SYST:ERR?", default: '0,"No error"', command_error: '-113,"Undefined header"'}
        dialogues:
          - {q: "*IDN?", r: "Sim,DAC,1,0"}
          - {q: "*OPC?", r: "1"}
          - {q: "SOUR:VOLT:ALL 0.500000,-1.250000,3.000000"}
          - {q: "SOUR:VOLT:ALL?", r: "0.500000,-1.250000,3.000000"}
          - {q: "OUTP ON"}
          - {q: "OUTP?", r: "1"}
      laser:
        eom:
          TCPIP SOCKET: {q: "\\n", r: "\\n"}
        error:
          error_queue:
            - {q: "SYST:ERR?", default: '0,"No error"', command_error: '-113,"Undefined header"'}
        dialogues:
          - {q: "*IDN?", r: "Sim,Laser,1,0"}
          - {q: "*OPC?", r: "1"}
          - {q: "EMON"}
          - {q: "STA?", r: "4"}
    resources:
      TCPIP::dac.sim::5025::SOCKET: {device: dac}
      ASRL7::INSTR: {device: dac}
      TCPIP::laser.sim::5025::SOCKET: {device: laser}
    """)
"""pyvisa-sim devices: a command the dialogues do not list exactly is error -113 in the queue (as on a real
SCPI instrument, the acknowledgement still says 1); each command of a joined message is matched alone."""


@pytest.fixture
def sim(tmp_path) -> str:
    pytest.importorskip("pyvisa_sim", reason="pyvisa-sim missing: scripts/install.sh --test")
    path = tmp_path / "devices.yaml"
    path.write_text(SIM)
    return f"{path}@sim"


@pytest.mark.parametrize("resource", ["TCPIP::dac.sim::5025::SOCKET", "ASRL7::INSTR"])
def test_the_profile_speaks_the_exact_wire_format(sim, resource) -> None:
    dac = ActuatorInstrument(resource, visa_library=sim)
    assert dac.open() == "Sim,DAC,1,0"
    dac.write_volts(np.array([0.5, -1.25, 3.0]))  # matched only if formatted and joined exactly so
    assert dac.read_volts(3).tolist() == [0.5, -1.25, 3.0]
    dac.set_output(True)
    with pytest.raises(InstrumentError, match="read-back has 3 values, expected 4"):
        dac.read_volts(4)
    dac.close()


def test_a_wrongly_formatted_write_shows_in_the_error_queue(sim) -> None:
    dac = ActuatorInstrument("TCPIP::dac.sim::5025::SOCKET", load_profile(overrides={"actuator": {
        "value_format": "{:.3f}"}}), visa_library=sim)
    dac.open()
    dac.write_volts(np.array([0.5, -1.25, 3.0]))  # acknowledged, but not understood
    with pytest.raises(InstrumentError, match="instrument error: -113 Undefined header"):
        dac.check_errors()


def test_a_wrong_acknowledgement_reads_the_error_queue(sim) -> None:
    dac = ActuatorInstrument("TCPIP::dac.sim::5025::SOCKET", load_profile(overrides={"common": {
        "ack_reply": "OK"}}), visa_library=sim)
    dac.open()
    with pytest.raises(InstrumentError, match="acknowledged '1', expected 'OK'"):
        dac.write_volts(np.array([0.5, -1.25, 3.0]))


def test_a_laser_whose_status_does_not_follow_is_an_error(sim) -> None:
    laser = LaserInstrument("TCPIP::laser.sim::5025::SOCKET", visa_library=sim)
    laser.open()
    with pytest.raises(InstrumentError, match="emission still off after switching it"):
        laser.set_emission(True)  # STA? says 4: bit 0 clear
    bit2 = LaserInstrument("TCPIP::laser.sim::5025::SOCKET", load_profile(overrides={"laser": {"emission_bit": 2}}),
                           visa_library=sim)
    bit2.open()
    bit2.set_emission(True)
    assert bit2.emission()


# --- the fake instrument over TCP (pyvisa-py) ------------------------------------------------------------


@pytest.fixture
def fake():
    with FakeInstrument(5) as f:
        yield f


def test_values_arrive_to_a_microvolt_and_the_output_switches(fake) -> None:
    dac = ActuatorInstrument(fake.resource, load_profile(overrides=FAST))
    assert dac.open().startswith("powerbeam,FakeInstrument")
    volts = np.array([0.1234567, -9.9999994, 0.0, 3.25, -1e-7])
    dac.write_volts(volts)
    assert np.abs(np.array(fake.volts) - volts).max() <= 5e-7
    assert np.abs(dac.read_volts(5) - volts).max() <= 5e-7
    assert not dac.output_enabled()
    dac.set_output(True)
    assert fake.output and dac.output_enabled()
    laser = LaserInstrument(fake.resource, load_profile(overrides=FAST))
    laser.open()
    laser.set_emission(True)
    assert fake.emission and laser.emission()
    laser.set_emission(False)
    assert not fake.emission


@pytest.mark.parametrize("join", [";", ""])
def test_socket_resources_disable_nagle(fake, join) -> None:
    """A separate write and *OPC? would wait ~45 ms for the instrument's delayed ACK with Nagle on."""
    dac = ActuatorInstrument(fake.resource, load_profile(overrides={"common": {"join": join}}))
    dac.open()
    sock = dac._inst.visalib.sessions[dac._inst.session].interface
    assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
    dac.write_volts(np.zeros(5))
    assert fake.writes == 1


def test_an_instrument_error_carries_its_message(fake) -> None:
    dac = ActuatorInstrument(fake.resource, load_profile(overrides=FAST))
    dac.open()
    dac.write_volts(np.full(5, 11.0))  # outside the fake's +-10 V: refused, error queued
    with pytest.raises(InstrumentError, match="instrument error: -222 Data out of range"):
        dac.check_errors()
    assert fake.volts == [0.0] * 5
    fake.inject(Fault.ERROR)
    dac.write_volts(np.ones(5))
    with pytest.raises(InstrumentError, match="-300 Device-specific error; injected"):
        dac.check_errors()
    dac.check_errors()  # the queue is empty again


@pytest.mark.parametrize("fault", [Fault.STALL, Fault.DROP])
def test_a_stall_or_a_dropped_connection_is_an_error_not_a_retry(fake, fault) -> None:
    dac = ActuatorInstrument(fake.resource, load_profile(overrides=FAST))
    dac.open()
    fake.inject(fault)
    with pytest.raises(InstrumentError, match="failed"):
        dac.write_volts(np.ones(5))
    assert fake.writes == 0
    assert sum(e.kind == "volts" for e in fake.snapshot()) == 0  # nothing written behind the caller's back


def test_an_instrument_that_is_not_there_is_one_line() -> None:
    with FakeInstrument(1) as gone:
        resource = gone.resource
    with pytest.raises(InstrumentError, match="refused") as err:
        ActuatorInstrument(resource, load_profile(overrides=FAST)).open()
    assert "\n" not in str(err.value)


def test_the_fake_watchdog_switches_off_an_idle_output() -> None:
    import time

    with FakeInstrument(2, watchdog_s=0.1) as fake:
        dac = ActuatorInstrument(fake.resource)
        dac.open()
        dac.set_output(True)
        deadline = time.monotonic() + 5
        while fake.output and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not fake.output and fake.snapshot()[-1].kind == "watchdog"


def test_without_pyvisa_or_aravis_the_drivers_say_what_to_install(monkeypatch) -> None:
    """The lean install (scripts/install.sh without --test) has neither: one line naming the command."""
    import sys

    from plant.drivers.genicam import CameraError, GenICamCamera

    monkeypatch.setitem(sys.modules, "pyvisa", None)
    monkeypatch.setitem(sys.modules, "gi", None)
    with pytest.raises(RigError, match=r"need pyvisa and pyvisa-py: run scripts/install.sh --test"):
        ActuatorInstrument("TCPIP::127.0.0.1::5025::SOCKET").open()
    with pytest.raises(CameraError, match=r"needs Aravis 0.8 .*run scripts/install.sh --test"):
        GenICamCamera("127.0.0.1").open()
