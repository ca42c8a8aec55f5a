"""Zenoh's threads in a process (protocol.session.ZenohThreads): what the first session starts, what it leaves.

Zenoh reads its runtime setting once per process, so each case runs in a fresh interpreter and reports the
threads it has (Linux: /proc/self/task/*/comm), the environment it leaves and what it says is in effect.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from powerbeam.launcher import free_port

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names from /proc")

_PROBE = textwrap.dedent("""
    import glob, json, os, sys, time
    from protocol.session import TransportConfig, TransportConfigError, zenoh_threads
    try:
        session = TransportConfig(listen=(sys.argv[1],), threads=sys.argv[2]).open()
    except TransportConfigError as exc:
        print(json.dumps({"error": str(exc)}))
        raise SystemExit(0)
    def names():
        return sorted(open(p).read().strip() for p in glob.glob("/proc/self/task/*/comm"))
    deadline = time.monotonic() + 10
    while not any(n[:3] in ("rx-", "tx-", "acc", "app", "net") for n in names()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # a new thread is named a moment after it starts: let every runtime's thread get its name
    print(json.dumps({"names": names(), "env": os.environ.get("ZENOH_RUNTIME"), "in_effect": zenoh_threads()}))
    session.close()
""")
_DEFAULT_RUNTIMES = {"acc-0", "app-0", "net-0"}  # Zenoh's own: one worker each (tx and rx start with a link)


def _probe(threads: str, runtime: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    out = subprocess.run([sys.executable, "-c", _PROBE, f"tcp/127.0.0.1:{free_port()}", threads], env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_shared_runs_every_runtime_on_one_thread_and_leaves_the_environment() -> None:
    got = _probe("shared")
    runtimes = {n for n in got["names"] if n[:3] in ("rx-", "tx-", "acc", "app", "net")}
    assert runtimes == {"rx-0"}
    assert got["env"] is None  # the processes this one starts choose their own
    assert got["in_effect"] == "shared"


def test_zenoh_keeps_zenohs_defaults() -> None:
    got = _probe("zenoh")
    assert _DEFAULT_RUNTIMES <= set(got["names"]) and got["env"] is None and got["in_effect"] == "zenoh"


def test_the_environment_variable_wins() -> None:
    given = "(app: (worker_threads: 2))"
    got = _probe("shared", runtime=given)
    assert {"app-0", "app-1"} <= set(got["names"])  # its setting, not the shared one
    assert got["env"] == given and got["in_effect"] == f"ZENOH_RUNTIME={given}"


def test_a_runtime_setting_zenoh_cannot_read_is_a_transport_error() -> None:
    got = _probe("shared", runtime="(rx: (no_such_field: 1))")
    assert got["error"].startswith("cannot open Zenoh session") and "no_such_field" in got["error"]
