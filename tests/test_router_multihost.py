"""Multi-host deployments: hosts emulated by network namespaces with a link to cut, and the loop through a router.

The namespace test needs root (or CAP_NET_ADMIN and CAP_SYS_ADMIN) and iproute2; it skips
with the reason otherwise. Topology (private addresses, deleted afterwards)::

    [plant ns] --data link-- [controller ns]     the link that is cut
        |                         |
    management links to this test's namespace (observers: frames and status)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import pytest

from powerbeam.launcher import Child
from protocol import keys
from protocol.codec import decode_frame, decode_status
from protocol.messages import FrameFlag
from protocol.session import TransportConfig, loopback
from tests.helpers import descendants, service, wait_exit, wait_listening

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)

RIG = "mh"
PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


class Hosts:
    """Two namespaces, ``plant`` and ``ctl``, joined by a data link, each with a management link to this namespace."""

    def __init__(self) -> None:
        tag = os.getpid() % 10000
        base = 100 + (os.getpid() % 50) * 3
        self.data_net, self.plant_net, self.ctl_net = (f"10.99.{base + i}" for i in range(3))
        self.ns = {"plant": f"pb{tag}-plant", "ctl": f"pb{tag}-ctl"}
        self.data_if = {"plant": f"pb{tag}dp", "ctl": f"pb{tag}dc"}
        self.created: list[str] = []
        self.root_links: list[str] = []

    def build(self) -> None:
        routes = subprocess.run(["ip", "-4", "route"], capture_output=True, text=True).stdout
        taken = [net for net in (self.data_net, self.plant_net, self.ctl_net) if f"{net}." in routes]
        if taken:
            pytest.skip(f"network namespaces: {', '.join(taken)}.0/24 already routed on this machine")
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            self.created.append(ns)
        p, c = self.ns["plant"], self.ns["ctl"]
        self._link(p, self.data_if["plant"], f"{self.data_net}.1", c, self.data_if["ctl"], f"{self.data_net}.2")
        tag = self.data_if["plant"][:-2]
        self._link(p, f"{tag}mp", f"{self.plant_net}.1", None, f"{tag}mpr", f"{self.plant_net}.2")
        self._link(c, f"{tag}mc", f"{self.ctl_net}.1", None, f"{tag}mcr", f"{self.ctl_net}.2")
        for ns in self.ns.values():
            _ip("-n", ns, "link", "set", "lo", "up")

    def _link(self, ns_a: str, if_a: str, ip_a: str, ns_b: str | None, if_b: str, ip_b: str) -> None:
        """A veth pair with one end in each namespace (``None``: this one), addressed /24, up."""
        _ip("link", "add", if_a, "type", "veth", "peer", "name", if_b)
        self.root_links.append(if_b)
        _ip("link", "set", if_a, "netns", ns_a)
        if ns_b:
            _ip("link", "set", if_b, "netns", ns_b)
        for ns, name, addr in ((ns_a, if_a, ip_a), (ns_b, if_b, ip_b)):
            where = ["-n", ns] if ns else []
            _ip(*where, "addr", "add", f"{addr}/24", "dev", name)
            _ip(*where, "link", "set", name, "up")

    def set_data_link(self, up: bool) -> None:
        _ip("-n", self.ns["ctl"], "link", "set", self.data_if["ctl"], "up" if up else "down")

    def delete(self) -> None:
        # Deleting a namespace destroys its veth ends, and with them their peers here.
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True, timeout=10)
        for name in self.root_links:  # only still here if building stopped half-way
            subprocess.run(["ip", "link", "delete", name], capture_output=True, timeout=10)
        self.created.clear()
        self.root_links.clear()

    def child(self, host: str, name: str, tmp, *args: str) -> Child:
        child = Child(name, ["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "powerbeam.cli", *args],
                      tmp / f"{name}.log")
        child.start()
        return child


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        pytest.skip("network namespaces: iproute2 ('ip') is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces: needs root (CAP_NET_ADMIN, CAP_SYS_ADMIN)")
    h = Hosts()
    try:
        h.build()
    except subprocess.CalledProcessError as exc:
        h.delete()
        pytest.skip(f"network namespaces cannot be created here: {' '.join(exc.cmd)}: {exc.stderr.strip()}")
    yield h
    h.delete()


class Observer:
    """A session in this namespace reaching one host over its management link: frames and status."""

    def __init__(self, endpoint: str) -> None:
        self.session = TransportConfig(connect=(endpoint,), extra={"listen/endpoints": []}).open()
        self.frames: list[tuple[float, int]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(keys.frame(RIG), self._on_frame)

    def _on_frame(self, sample) -> None:
        flags = decode_frame(sample.payload.to_bytes()).flags
        with self._lock:
            self.frames.append((time.monotonic(), flags))

    def frames_after(self, t: float) -> list[int]:
        with self._lock:
            return [flags for when, flags in self.frames if when > t]

    def status(self, node: str) -> dict:
        for reply in self.session.get(keys.status(RIG, node), timeout=2.0):
            if reply.ok is not None:
                st = decode_status(reply.ok.payload.to_bytes())
                return {"state": st.state, **st.counters}
        return {}

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def test_link_cut_puts_the_plant_in_its_safe_state_and_the_loop_resumes(tmp_path, hosts) -> None:
    plant_ip, ctl_ip = f"{hosts.data_net}.1", f"{hosts.data_net}.2"
    # Small frames at 20 Hz: the link is down for a few seconds, well inside what the socket
    # buffers hold, so the cut stays a cut and not a stalled publisher (docs/hardware.md).
    plant = hosts.child("plant", "plant", tmp_path, "plant", "--rig", RIG, "--mode", "freerun", "--frame-rate", "20",
                        "--listen", f"tcp/{plant_ip}:{PORT}", "--listen", f"tcp/{hosts.plant_net}.1:{PORT}",
                        "--set", "grid=16", "--set", "half_width=1.5")
    ctl = hosts.child("ctl", "controller", tmp_path, "controller", "--rig", RIG, "--connect", f"tcp/{plant_ip}:{PORT}",
                      "--listen", f"tcp/{ctl_ip}:{PORT}", "--listen", f"tcp/{hosts.ctl_net}.1:{PORT}",
                      "--exchanges", "0", "--quiet")
    observers: list[Observer] = []
    try:
        at_plant = Observer(f"tcp/{hosts.plant_net}.1:{PORT}")
        observers.append(at_plant)
        at_ctl = Observer(f"tcp/{hosts.ctl_net}.1:{PORT}")
        observers.append(at_ctl)
        _until(lambda: at_ctl.status("controller").get("exchanges", 0) >= 40, 60, "the loop never ran")
        start = time.monotonic()
        _until(lambda: any(not f & FrameFlag.SAFE_STATE for f in at_plant.frames_after(start)), 10,
               "the plant never left its safe state")

        hosts.set_data_link(False)
        cut = time.monotonic()
        _until(lambda: any(f & FrameFlag.SAFE_STATE for f in at_plant.frames_after(cut)), 10,
               "no SAFE_STATE frame after the link was cut")
        _until(lambda: at_plant.status("plant").get("state") == "safe", 10, "the plant's status is not safe")
        assert at_plant.status("plant")["watchdog_trips"] >= 1
        stalled = at_ctl.status("controller")["exchanges"]

        hosts.set_data_link(True)
        restored = time.monotonic()
        _until(lambda: at_ctl.status("controller").get("exchanges", 0) >= stalled + 40, 60,
               "the controller did not resume after the link came back")
        _until(lambda: any(not f & FrameFlag.SAFE_STATE for f in at_plant.frames_after(restored)), 10,
               "the plant did not leave its safe state after the link came back")
        assert plant.poll() is None and ctl.poll() is None
    finally:
        for o in observers:
            o.close()
        ctl.stop()
        plant.stop()
    assert plant.poll() == 0, (tmp_path / "plant.log").read_text()
    assert not descendants()


def test_loop_through_a_router(tmp_path, free_ports) -> None:
    """Plant and controller as Zenoh clients of ``powerbeam router``: every message goes through it."""
    router_port, plant_port = free_ports(2)
    router = Child("router", [sys.executable, "-m", "powerbeam.cli", "router", "--listen", loopback(router_port)],
                   tmp_path / "router.log")
    router.start()
    wait_listening(router, router_port)
    client = ("--zenoh-mode", "client", "--connect", loopback(router_port))
    plant = service("plant", tmp_path, "plant", "--rig", RIG, *client, "--listen", loopback(plant_port),
                    "--set", "grid=64")
    ctl = service("controller", tmp_path, "controller", "--rig", RIG, *client, "--exchanges", "200",
                  "--summary", str(tmp_path / "summary.json"), "--quiet")
    try:
        assert wait_exit(ctl, 120) == 0, (tmp_path / "controller.log").read_text()
    finally:
        ctl.stop()
        plant.stop()
        router.stop()
    assert '"exchanges": 200' in (tmp_path / "summary.json").read_text()
    assert router.poll() == 0 and "stopped" in (tmp_path / "router.log").read_text()
    assert not descendants()
