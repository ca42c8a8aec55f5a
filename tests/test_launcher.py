"""The launcher's own choices (powerbeam.launcher), without starting services."""

from __future__ import annotations

import socket

import pytest

from powerbeam.launcher import LaunchError


def test_listen_ports_are_free_distinct_and_never_ephemeral(tmp_path, monkeypatch) -> None:
    """The launcher's listen ports lie outside the kernel's ephemeral range, which an outgoing connection's local
    end is drawn from (before this, the recorder once failed to listen because the controller's connection to
    the plant had just been given its port); a port in use is skipped; no room is a clear error."""
    from powerbeam import launcher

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
    if all(launcher._bindable(p) for p in outside):  # none of them taken on this machine just now
        for _ in range(20):  # wherever the search starts
            assert sorted(launcher.free_ports(3, set())) == outside
