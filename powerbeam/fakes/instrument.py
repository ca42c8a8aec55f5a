"""A fake SCPI instrument on TCP: the default profile of plant/drivers/scpi.py, for tests, benchmarks and demos.

One asyncio TCP server (in its own thread) plays both instruments of a lab, a K-channel voltage
source and the MOPA laser, so that a single log records the order of everything the driver did
across both connections (EMOFF before the safe command before OUTP OFF). It speaks what a real
SCPI instrument speaks: newline-terminated messages, commands joined by ``;``, the replies of the
queries in one message joined by ``;``, an error queue read by ``SYST:ERR?``.

Also, as real instruments have: an output enable, a device watchdog (output and emission off when
nothing arrived for ``watchdog_s`` while the output is on), a voltage range (a value outside it is
error -222 and nothing is applied), and faults to inject into the next ``SOUR:VOLT:ALL`` write:
an error reply, a wrong read-back, a dropped connection, a stall.
"""

from __future__ import annotations

import asyncio
import enum
import threading
import time
from dataclasses import dataclass

IDENTITY = "powerbeam,FakeInstrument,0,1.0"
NO_ERROR = '0,"No error"'


class Fault(enum.StrEnum):
    """A fault the next ``SOUR:VOLT:ALL`` write meets (one shot)."""

    ERROR = "error"
    """The values are refused (not applied) and error -300 is queued; the acknowledgement still says 1."""
    WRONG_READBACK = "wrong-readback"
    """The values are applied, but the next read-back says 0.1 V more on channel 0."""
    DROP = "drop"
    """The connection is closed on receipt, nothing applied."""
    STALL = "stall"
    """Nothing applied and that connection never answers again."""


@dataclass(frozen=True)
class Event:
    """One thing the instrument did, in order: ``kind`` is volts, output, emission, watchdog, fault,
    connect, disconnect."""

    index: int
    time_s: float
    kind: str
    value: object = None


class FakeInstrument:
    """The server; ``start()`` binds ``host:port`` (0 = any free port) and returns the port."""

    def __init__(self, channels: int, *, host: str = "127.0.0.1", port: int = 0, volts_min: float = -10.0,
                 volts_max: float = 10.0, watchdog_s: float | None = None) -> None:
        self.channels, self.host, self.port = int(channels), host, int(port)
        self.volts_min, self.volts_max, self.watchdog_s = volts_min, volts_max, watchdog_s
        self.volts = [0.0] * self.channels
        self.output = False
        self.emission = False
        self.errors: list[tuple[int, str]] = []
        self.events: list[Event] = []
        self.writes = 0
        self._faults: list[Fault] = []
        self._readback_offset = 0.0
        self._last_message = time.monotonic()
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._watchdog_task: asyncio.Task | None = None

    # --- control from the test's thread ------------------------------------------------------

    def start(self) -> int:
        ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(ready,), name="fake-instrument", daemon=True)
        self._thread.start()
        if not ready.wait(10) or self._server is None:
            raise RuntimeError(f"fake instrument could not listen on {self.host}:{self.port}")
        return self.port

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and self._thread is not None:
            asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(10)
            self._thread.join(10)
        self._loop = self._thread = None

    def __enter__(self) -> FakeInstrument:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def resource(self) -> str:
        """The VISA resource name of this server."""
        return f"TCPIP::{self.host}::{self.port}::SOCKET"

    def inject(self, fault: Fault) -> None:
        """Arm ``fault`` for the next ``SOUR:VOLT:ALL`` write (faults queue in order)."""
        with self._lock:
            self._faults.append(Fault(fault))

    def snapshot(self) -> list[Event]:
        with self._lock:
            return list(self.events)

    # --- the server --------------------------------------------------------------------------

    def _serve(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(asyncio.start_server(self._client, self.host, self.port))
        except OSError:
            ready.set()
            loop.close()
            return
        self.port = self._server.sockets[0].getsockname()[1]
        watchdog = loop.create_task(self._watchdog()) if self.watchdog_s is not None else None
        self._watchdog_task = watchdog
        ready.set()
        loop.run_forever()
        loop.close()

    async def _shutdown(self) -> None:
        loop = asyncio.get_running_loop()
        self._server.close()
        for writer in list(self._writers):
            writer.close()
        # Closed transports end every client's readline; cancelling the tasks instead trips a 3.11
        # asyncio bug (the streams' done-callback reads the cancelled task's exception).
        if self._watchdog_task is not None:
            self._watchdog_task.cancel()
        clients = [t for t in asyncio.all_tasks(loop) if t not in (asyncio.current_task(), self._watchdog_task)]
        await asyncio.wait(clients, timeout=2) if clients else None
        loop.call_soon(loop.stop)

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(self.watchdog_s / 4)
            if (self.output or self.emission) and time.monotonic() - self._last_message > self.watchdog_s:
                self.output = self.emission = False
                self._log("watchdog")

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        self._log("connect")
        stalled = False
        try:
            while line := await reader.readline():
                self._last_message = time.monotonic()
                if stalled:
                    continue
                replies, action = self._message(line.decode(errors="replace").strip())
                if action is Fault.DROP:
                    break
                if action is Fault.STALL:
                    stalled = True
                    continue
                if replies:
                    writer.write((";".join(replies) + "\n").encode())
                    await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._writers.discard(writer)
            self._log("disconnect")
            writer.close()

    # --- the instrument ------------------------------------------------------------------------

    def _log(self, kind: str, value: object = None) -> None:
        with self._lock:
            self.events.append(Event(len(self.events), time.monotonic(), kind, value))

    def _message(self, message: str) -> tuple[list[str], Fault | None]:
        """The replies of one message's commands, and a fault that stops the connection (drop, stall)."""
        replies: list[str] = []
        for command in (c.strip() for c in message.split(";")):
            if not command:
                continue
            header, _, argument = command.partition(" ")
            header = header.upper()
            if header == "SOUR:VOLT:ALL":
                with self._lock:
                    fault = self._faults.pop(0) if self._faults else None
                if fault is not None:
                    self._log("fault", fault.value)
                if fault in (Fault.DROP, Fault.STALL):
                    return replies, fault
                self._set_volts(argument, refuse=fault is Fault.ERROR)
                if fault is Fault.WRONG_READBACK:
                    self._readback_offset = 0.1
            else:
                reply = self._simple(header, argument.strip().upper())
                if reply is not None:
                    replies.append(reply)
        return replies, None

    def _simple(self, header: str, argument: str) -> str | None:
        if header == "*IDN?":
            return IDENTITY
        if header == "*OPC?":
            return "1"
        if header == "SYST:ERR?":
            code, message = self.errors.pop(0) if self.errors else (0, "No error")
            return f'{code},"{message}"'
        if header == "SOUR:VOLT:ALL?":
            values = list(self.volts)
            values[0] += self._readback_offset
            self._readback_offset = 0.0
            return ",".join(f"{v:.6f}" for v in values)
        if header == "OUTP" and argument in ("ON", "OFF", "1", "0"):
            self.output = argument in ("ON", "1")
            self._log("output", self.output)
        elif header == "OUTP?":
            return "1" if self.output else "0"
        elif header in ("EMON", "EMOFF"):
            self.emission = header == "EMON"
            self._log("emission", self.emission)
        elif header == "STA?":
            return str(int(self.emission) | int(self.output) << 1)
        else:
            self.errors.append((-113, f"Undefined header; {header}"))
        return None

    def _set_volts(self, argument: str, refuse: bool) -> None:
        try:
            values = [float(v) for v in argument.split(",")]
        except ValueError:
            self.errors.append((-104, "Data type error"))
            return
        if len(values) != self.channels:
            self.errors.append((-109, f"Missing parameter; {len(values)} values for {self.channels} channels"))
        elif any(not self.volts_min <= v <= self.volts_max for v in values):
            self.errors.append((-222, "Data out of range"))
        elif refuse:
            self.errors.append((-300, "Device-specific error; injected"))
        else:
            self.volts = values
            self.writes += 1
            self._log("volts", tuple(values))
