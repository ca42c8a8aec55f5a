"""Message-based instruments through PyVISA: an actuator instrument and a MOPA laser, by a command profile.

An *actuator instrument* is a multichannel DAC or piezo/phase controller that takes all K channel
values (volts) in one write; the *laser* is the MOPA's emission switch and status. Both speak text
commands over a VISA message-based resource: a TCP socket (``TCPIP::host::port::SOCKET``) or a serial
line (``ASRL...``), through the pure-Python ``pyvisa-py`` backend by default (no vendor VISA needed).

Every vendor's command set differs, so the commands are a *profile*: a TOML file merged over the
packaged default (``plant/drivers/profiles/default.toml``, shown in docs/hardware.md). The rules the
driver keeps whatever the profile:

- a write is acknowledged (``*OPC?`` -> ``1`` by default) before it counts as done. The write and
  its acknowledgement go in one message (``join``), and TCP_NODELAY is set on socket resources:
  either alone avoids the ~45 ms that Nagle's algorithm and the instrument's delayed ACK add to a
  separate write + query pair (../shared/reference/hardware.md, measured here);
- the error queue (``SYST:ERR?``) is read after every configuration and after any failed write, and
  a non-zero code is an :class:`InstrumentError` carrying the instrument's message;
- a timeout, a lost connection, a wrong acknowledgement or an unparsable reply is an
  :class:`InstrumentError` at once: never retried, since a retried write to an actuator in an unknown
  state would hide the fault from the rig (plant/drivers/lab.py), which goes to FAULT on it.

pyvisa is imported only when an instrument opens, so the rest of the plant needs none of it.
"""

from __future__ import annotations

import re
import socket
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from plant.rig import RigError
from protocol.settings import validate_settings

INSTALL_HINT = "scripts/install.sh --test (or pip install -e '.[hardware]')"
_ERROR_REPLY = re.compile(r'^\s*([+-]?\d+)\s*(?:,\s*"?(.*?)"?)?\s*$')
_MAX_QUEUED_ERRORS = 32  # a queue that never empties is itself a fault, not a reason to loop forever


class InstrumentError(RigError):
    """An instrument refused, failed or stopped answering (its resource name is in the message)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ConnectionSettings(_Section):
    read_termination: str
    write_termination: str
    timeout_s: float = Field(gt=0)
    baud_rate: int = Field(gt=0)


class CommonCommands(_Section):
    identify: str
    error_query: str
    no_error_code: int
    ack_query: str
    ack_reply: str
    join: str


class ActuatorCommands(_Section):
    write_all: str
    read_all: str
    value_format: str
    separator: str
    output_on: str
    output_off: str
    output_query: str
    output_on_reply: str


class LaserCommands(_Section):
    emission_on: str
    emission_off: str
    status_query: str
    emission_bit: int = Field(ge=0, le=63)


class ScpiProfile(_Section):
    """The command set of one instrument (a TOML file merged over the packaged default)."""

    connection: ConnectionSettings
    common: CommonCommands
    actuator: ActuatorCommands
    laser: LaserCommands
    source: str = "default"


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def load_profile(path: str | Path | None = None, overrides: dict | None = None) -> ScpiProfile:
    """The default profile, with the TOML file ``path`` and then ``overrides`` merged over it.

    A missing file, bad TOML, an unknown key or a wrong type is a one-line :class:`RigError`.
    """
    default = resources.files("plant.drivers").joinpath("profiles/default.toml").read_text()
    data = tomllib.loads(default)
    source = "default"
    if path is not None:
        try:
            data = _merge(data, tomllib.loads(Path(path).read_text()))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise RigError(f"SCPI profile {path}: {exc}") from None
        source = str(path)
    data = _merge(data, overrides or {})
    return validate_settings(ScpiProfile, {**data, "source": source}, f"SCPI profile {source}", RigError)


def parse_error(reply: str) -> tuple[int, str]:
    """``<code>,"<message>"`` (the SCPI error queue's reply) -> (code, message)."""
    match = _ERROR_REPLY.match(reply)
    if not match:
        raise ValueError(f"not an error-queue reply: {reply!r}")
    return int(match.group(1)), match.group(2) or ""


def _pyvisa():
    try:
        import pyvisa
    except ImportError:
        raise RigError(f"the SCPI drivers need pyvisa and pyvisa-py: run {INSTALL_HINT}") from None
    return pyvisa


def _no_delay(inst, pyvisa) -> bool:
    """Set TCP_NODELAY on a socket resource: without it a write and the query after it wait for the
    instrument's delayed ACK (~45 ms). pyvisa-py 0.8.1 refuses the VISA attribute (its setter is not
    wired), so its session's socket is set directly; a backend with neither keeps Nagle, which the
    joined acknowledgement (``join``) already avoids."""
    try:
        inst.set_visa_attribute(pyvisa.constants.VI_ATTR_TCPIP_NODELAY, pyvisa.constants.VI_TRUE)
        return True
    except Exception:  # noqa: S110 - fall back to the socket below
        pass
    sock = getattr(getattr(inst.visalib, "sessions", {}).get(inst.session), "interface", None)
    if isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return True
    return False


class ScpiInstrument:
    """One message-based VISA resource spoken to by a :class:`ScpiProfile` (opened by :meth:`open`)."""

    def __init__(self, resource: str, profile: ScpiProfile | None = None, *, visa_library: str = "@py") -> None:
        self.resource = resource
        self.profile = profile or load_profile()
        self.visa_library = visa_library
        self.identity = ""
        self._manager = None
        self._inst = None

    @property
    def is_open(self) -> bool:
        return self._inst is not None

    def open(self) -> str:
        """Connect, identify (``*IDN?``) and empty the error queue; returns the identification."""
        pyvisa = _pyvisa()
        conn = self.profile.connection
        try:
            self._manager = pyvisa.ResourceManager(self.visa_library)
            inst = self._manager.open_resource(self.resource, read_termination=conn.read_termination,
                                               write_termination=conn.write_termination,
                                               timeout=int(round(conn.timeout_s * 1000)))
        except Exception as exc:  # pyvisa raises VisaIOError, ValueError, OSError... by backend
            self.close()
            raise InstrumentError(f"{self.resource}: cannot open: {exc}") from None
        self._inst = inst
        if self.resource.upper().startswith("ASRL"):
            inst.baud_rate = conn.baud_rate
        if self.resource.upper().endswith("SOCKET"):
            _no_delay(inst, pyvisa)
        try:
            self.identity = self.query(self.profile.common.identify).strip()
            self.check_errors()
        except InstrumentError:
            self.close()
            raise
        return self.identity

    def close(self) -> None:
        """Close the resource (idempotent; errors while closing a dead connection are ignored)."""
        inst, manager, self._inst, self._manager = self._inst, self._manager, None, None
        for thing in (inst, manager):
            if thing is not None:
                try:
                    thing.close()
                except Exception:  # noqa: S110 - the connection is gone either way
                    pass

    # --- the wire -----------------------------------------------------------------------

    def write(self, message: str) -> None:
        self._require_open()
        try:
            self._inst.write(message)
        except Exception as exc:
            raise InstrumentError(f"{self.resource}: write {self._short(message)} failed: {exc}") from None

    def query(self, message: str) -> str:
        self._require_open()
        try:
            return self._inst.query(message)
        except Exception as exc:
            raise InstrumentError(f"{self.resource}: query {self._short(message)} failed: {exc}") from None

    def write_acknowledged(self, message: str) -> None:
        """Write ``message`` and wait for its acknowledgement; a wrong one reads the error queue and raises."""
        common = self.profile.common
        if not common.ack_query:  # an instrument without one: the caller verifies by a query instead
            self.write(message)
            return
        if common.join:
            reply = self.query(f"{message}{common.join}{common.ack_query}")
        else:
            self.write(message)
            reply = self.query(common.ack_query)
        if reply.strip() != common.ack_reply:
            self.check_errors()
            raise InstrumentError(f"{self.resource}: {self._short(message)} acknowledged {reply.strip()!r}, "
                                  f"expected {common.ack_reply!r}")

    def check_errors(self) -> None:
        """Read the error queue until it says no error; any error is an :class:`InstrumentError`."""
        common = self.profile.common
        if not common.error_query:
            return
        errors = []
        for _ in range(_MAX_QUEUED_ERRORS):
            reply = self.query(common.error_query)
            try:
                code, message = parse_error(reply)
            except ValueError as exc:
                raise InstrumentError(f"{self.resource}: {exc}") from None
            if code == common.no_error_code:
                break
            errors.append(f"{code} {message}".strip())
        else:
            errors.append(f"(the error queue did not empty in {_MAX_QUEUED_ERRORS} reads)")
        if errors:
            raise InstrumentError(f"{self.resource}: instrument error: {'; '.join(errors)}")

    def _require_open(self) -> None:
        if self._inst is None:
            raise InstrumentError(f"{self.resource}: not open")

    @staticmethod
    def _short(message: str) -> str:
        return repr(message if len(message) <= 40 else message[:37] + "...")


class ActuatorInstrument(ScpiInstrument):
    """A K-channel voltage source: all values in one write, read back, output enable."""

    def write_volts(self, volts: np.ndarray) -> None:
        """Set all K channels (volts) in one acknowledged write."""
        a = self.profile.actuator
        values = a.separator.join(a.value_format.format(float(v)) for v in volts)
        self.write_acknowledged(a.write_all.format(values=values))

    def read_volts(self, channels: int) -> np.ndarray:
        """The K values the instrument says it outputs."""
        reply = self.query(self.profile.actuator.read_all)
        try:
            values = np.array([float(v) for v in reply.strip().split(self.profile.actuator.separator)])
        except ValueError:
            raise InstrumentError(f"{self.resource}: read-back {self._short(reply)} is not numbers") from None
        if values.size != channels:
            raise InstrumentError(f"{self.resource}: read-back has {values.size} values, expected {channels}")
        return values

    def set_output(self, on: bool) -> None:
        """Enable or disable the output, acknowledged and then verified by the output query."""
        a = self.profile.actuator
        self.write_acknowledged(a.output_on if on else a.output_off)
        if self.output_enabled() != on:
            raise InstrumentError(f"{self.resource}: output still {'off' if on else 'on'} after switching it")

    def output_enabled(self) -> bool:
        return self.query(self.profile.actuator.output_query).strip() == self.profile.actuator.output_on_reply


class LaserInstrument(ScpiInstrument):
    """The MOPA laser: emission on/off, verified by the status word."""

    def set_emission(self, on: bool) -> None:
        """Switch emission, then read the status and check that it did switch."""
        laser = self.profile.laser
        self.write_acknowledged(laser.emission_on if on else laser.emission_off)
        if self.emission() != on:
            raise InstrumentError(f"{self.resource}: emission still {'off' if on else 'on'} after switching it")

    def emission(self) -> bool:
        """Bit ``emission_bit`` of the status word."""
        reply = self.query(self.profile.laser.status_query)
        try:
            status = int(reply.strip())
        except ValueError:
            raise InstrumentError(f"{self.resource}: status {self._short(reply)} is not an integer") from None
        return bool((status >> self.profile.laser.emission_bit) & 1)
