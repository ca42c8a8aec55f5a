"""The child processes' own choices (powerbeam.processes: ports, the process group), without starting services."""

from __future__ import annotations

import socket
import sys

import pytest

from powerbeam.launcher import LaunchError
from powerbeam.processes import ProcessGroup


def test_listen_ports_are_free_distinct_and_never_ephemeral(tmp_path, monkeypatch) -> None:
    """The launcher's listen ports lie outside the kernel's ephemeral range, which an outgoing connection's local
    end is drawn from (before this, the recorder once failed to listen because the controller's connection to
    the plant had just been given its port); a port in use is skipped; no room is a clear error."""
    from powerbeam import processes as launcher

    ephemeral = launcher._ephemeral_range()
    taken: set[int] = set()
    ports = launcher.free_ports(50, taken)
    assert len(set(ports)) == 50 and taken == set(ports)
    assert not any(p in ephemeral for p in ports) and all(p >= 10000 for p in ports)
    with socket.socket() as connection:  # a connection's local end is an ephemeral port
        listener = socket.create_server(("127.0.0.1", ports[0]))
        connection.connect(("127.0.0.1", ports[0]))
        assert connection.getsockname()[1] in ephemeral
        listener.close()
    # The range is the kernel's; a port in use (here: listening) is not handed out.
    (tmp_path / "range").write_text("40000\t40010\n")
    monkeypatch.setattr(launcher, "EPHEMERAL_RANGE", tmp_path / "range")
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        monkeypatch.setattr(launcher, "LISTEN_PORTS", range(port, port + 1))
        with pytest.raises(LaunchError, match="no free loopback port"):
            launcher.free_ports(1)
    monkeypatch.setattr(launcher, "LISTEN_PORTS", range(39998, 40012))
    outside = [39998, 39999, 40011]  # the only ones not in the (pretended) ephemeral range
    if all(launcher.bind_error(p) is None for p in outside):  # none of them taken on this machine just now
        for _ in range(20):  # wherever the search starts
            assert sorted(launcher.free_ports(3, set())) == outside


def _python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_a_group_stops_its_children_in_order_whatever_happens(tmp_path) -> None:
    stopped = tmp_path / "order"
    # Each child appends its name to one file when SIGTERM arrives: the order they were stopped in.
    code = ("import signal, sys, time; name = sys.argv[1]; signal.signal(signal.SIGTERM, lambda *_: "
            f"(open({str(stopped)!r}, 'a').write(name + ' '), sys.exit(0))); print('ready', name, flush=True); "
            "time.sleep(60)")
    with pytest.raises(RuntimeError, match="inside"):
        with ProcessGroup(tmp_path, stop_order=("b", "c")) as group:
            for name in "abcd":
                group.start(name, _python(code) + [name])
            for child in group.children:
                assert group.wait_ready(child) == child.name
            raise RuntimeError("inside the block")
    assert stopped.read_text().split() == ["b", "c", "d", "a"]  # the named ones, then the others newest first
    assert all(c.poll() is not None for c in group.children)


def test_a_child_that_dies_is_named_with_its_last_line(tmp_path) -> None:
    with ProcessGroup(tmp_path) as group:
        group.start("worker", _python("import time; time.sleep(60)"))
        group.start("helper", _python("print('no licence'); raise SystemExit(3)"))
        with pytest.raises(LaunchError, match=r"helper exited early \(exit 3\): no licence"):
            group.wait_until(lambda: False, 30, "never")
    with ProcessGroup(tmp_path / "again") as group:
        main = group.start("main", _python("print('bad input'); raise SystemExit(2)"))
        with pytest.raises(LaunchError, match=r"main failed \(exit 2\): bad input"):
            group.wait_for(main, 30)
    with ProcessGroup(tmp_path / "slow") as group:
        slow = group.start("slow", _python("import time; time.sleep(60)"))
        with pytest.raises(LaunchError, match="slow did not finish within 0.2 s"):
            group.wait_for(slow, 0.2)
